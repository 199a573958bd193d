"""`forewarn serve`: serve a bundle over HTTP (uvicorn) and zenoh. Flags override FOREWARN_* settings.

On SIGINT/SIGTERM the engine stops taking work first (new requests and /readyz get 503), uvicorn then
waits for in-flight requests, and the engine drains its queue before the process exits."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger("forewarn.serve")

# flag -> settings field, for the flags that map one to one
_FIELDS = ("bundle", "device", "host", "port", "zenoh_mode", "zenoh_listen", "zenoh_connect", "zenoh_prefix",
           "server_id", "batch_window_ms", "max_batch", "queue_size", "torch_threads", "default_k")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bundle", type=Path, help="bundle directory (default: bundles/cup in the repo)")
    parser.add_argument("--device", help="torch device: cpu, cuda, cuda:1 (default: cuda if present)")
    parser.add_argument("--host", help="HTTP address (default 0.0.0.0)")
    parser.add_argument("--port", type=int, help="HTTP port (default 8000)")
    parser.add_argument("--no-zenoh", action="store_true", help="serve HTTP only")
    parser.add_argument("--zenoh-mode", choices=("peer", "client", "router"))
    parser.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                        help="zenoh endpoint to listen on, repeatable (default tcp/0.0.0.0:7447)")
    parser.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                        help="zenoh endpoint (router or peer) to connect to, repeatable")
    parser.add_argument("--no-multicast", action="store_true", help="turn zenoh multicast scouting off")
    parser.add_argument("--zenoh-prefix", help="key-expression prefix (default forewarn)")
    parser.add_argument("--server-id", help="this replica's id in zenoh keys (default: host name + random)")
    parser.add_argument("--batch-window-ms", type=float)
    parser.add_argument("--max-batch", type=int)
    parser.add_argument("--queue-size", type=int)
    parser.add_argument("--default-k", type=int)
    parser.add_argument("--torch-threads", type=int)
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument("--log-format", choices=("json", "text"), default="json")


def head_timeout_protocol(timeout_s: float):
    """uvicorn's h11 protocol with a deadline for each request head. uvicorn has none, so a client that
    connects and stalls before or inside its headers would hold its socket for ever (the app bounds
    the body itself)."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class HeadTimeoutH11(H11Protocol):
        _head_timer = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._head_timer = self.loop.call_later(timeout_s, self._head_timed_out)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            waiting_for_head = self.conn.their_state is h11.IDLE
            if waiting_for_head and self._head_timer is None:
                self._head_timer = self.loop.call_later(timeout_s, self._head_timed_out)
            elif not waiting_for_head:
                self._cancel_head_timer()

        def connection_lost(self, exc) -> None:
            self._cancel_head_timer()
            super().connection_lost(exc)

        def _cancel_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                self.transport.close()

    return HeadTimeoutH11


def run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from .app import create_app
    from .logging_setup import configure
    from .settings import Settings

    overrides = {f: getattr(args, f) for f in _FIELDS if getattr(args, f, None) is not None}
    if args.no_zenoh:
        overrides["zenoh"] = False
    if args.no_multicast:
        overrides["zenoh_multicast_scouting"] = False
    try:
        settings = Settings(**overrides)
    except ValidationError as e:
        print(f"forewarn serve: invalid settings:\n{e}", file=sys.stderr)
        return 2
    if not (settings.bundle / "bundle.json").is_file():
        print(f"forewarn serve: no bundle at {settings.bundle} (bundle.json missing). Train one with "
              "`forewarn train-narrator`, or pass --bundle DIR / FOREWARN_BUNDLE.", file=sys.stderr)
        return 2
    configure(args.log_level, args.log_format)
    app = create_app(settings)
    engine = app.state.engine

    class Server(uvicorn.Server):
        def handle_exit(self, sig, frame) -> None:
            engine.begin_shutdown()  # new work gets 503 while uvicorn waits for in-flight requests
            super().handle_exit(sig, frame)

    server = Server(uvicorn.Config(app, host=settings.host, port=settings.port, log_config=None,
                                   http=head_timeout_protocol(settings.read_timeout_s),
                                   timeout_graceful_shutdown=int(settings.drain_timeout_s) or None))

    def fatal(error: str) -> None:
        log.error("bundle %s could not be served: %s", settings.bundle, error)
        server.should_exit = True

    app.state.on_fatal = fatal
    log.info("serving %s on http://%s:%d (zenoh %s)", settings.bundle, settings.host, settings.port,
             settings.zenoh_listen if settings.zenoh else "off")
    server.run()
    return 1 if engine.error is not None else 0  # close() leaves state "stopped", the error stays
