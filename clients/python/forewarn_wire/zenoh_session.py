"""The zenoh side of the wire: a session's configuration (a JSON5 file, then explicit overrides) and
the attachment each pub/sub result carries (which request it answers, and which server answered)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path


def zenoh_config(config_file: str | Path | None = None, *, mode: str | None = None,
                 listen: Sequence[str] | None = None, connect: Sequence[str] | None = None,
                 multicast_scouting: bool | None = None):
    """A zenoh session configuration: the JSON5 file (TLS, mutual TLS, access control, ...) or zenoh's
    defaults, then each argument that is given (not None; endpoint lists: not empty) overrides its key."""
    import zenoh

    cfg = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    for key, value in (("mode", mode), ("listen/endpoints", list(listen or []) or None),
                       ("connect/endpoints", list(connect or []) or None),
                       ("scouting/multicast/enabled", multicast_scouting)):
        if value is not None:
            cfg.insert_json5(key, json.dumps(value))
    return cfg


def result_attachment(request_id: str, server_id: str) -> bytes:
    """What the service attaches to each pub/sub result: which request it answers, and who answered."""
    return json.dumps({"request_id": request_id, "server_id": server_id}).encode()


def read_result_attachment(attachment) -> dict:
    try:
        doc = json.loads(attachment.to_bytes()) if attachment is not None else {}
    except (ValueError, UnicodeDecodeError):
        return {}
    return doc if isinstance(doc, dict) else {}
