"""`forewarn serve`: serve a bundle over HTTP (uvicorn) and zenoh. Its flags are made from Settings
(one per setting, the API key excepted) and override the FOREWARN_* environment variables.

On SIGINT/SIGTERM the engine stops taking work first (new requests and /readyz get 503), uvicorn then
waits for in-flight requests, and the engine drains its queue before the process exits."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import types
import typing

log = logging.getLogger("forewarn.serve")

# a secret on a command line is visible to every user of the machine: environment only
NOT_A_FLAG = {"api_key", "episode_key"}
ALIASES = {"zenoh_multicast_scouting": "--no-multicast"}  # a short "off" flag kept beside the generated pair


def _flag_type(annotation):
    """The argparse conversion of a settings field's type: X of `X | None`, the items of a list."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (list, typing.Union, types.UnionType) and args:
        return _flag_type(args[0])
    return annotation


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per setting, from Settings itself: its type, choices, description and default."""
    from .settings import Settings

    for name, field in Settings.model_fields.items():
        if name in NOT_A_FLAG:
            continue
        kind = _flag_type(field.annotation)
        flag = "--" + name.replace("_", "-")
        default = "computed" if field.default_factory is not None else field.default
        help_text = f"{field.description or name.replace('_', ' ')} (FOREWARN_{name.upper()}; default {default})"
        if kind is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, help=help_text)
            if name in ALIASES:
                parser.add_argument(ALIASES[name], dest=name, action="store_false", help=f"same as --no-{flag[2:]}")
        elif typing.get_origin(kind) is typing.Literal:
            parser.add_argument(flag, dest=name, choices=typing.get_args(kind), help=help_text)
        elif typing.get_origin(field.annotation) is list:
            parser.add_argument(flag, dest=name, type=kind, action="append", metavar="ENDPOINT",
                                help=help_text + "; repeatable")
        else:
            parser.add_argument(flag, dest=name, type=kind, help=help_text)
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


def set_cpu_priority(nice: int) -> None:
    """Every thread's nice value: on Linux it is a thread's own, and only threads started later inherit it."""
    threads = [int(t) for t in os.listdir("/proc/self/task")] if os.path.isdir("/proc/self/task") else [0]
    for tid in threads:
        os.setpriority(os.PRIO_PROCESS, tid, nice)


def run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from .logging_setup import configure
    from .server import create_server
    from .settings import Settings

    overrides = {f: getattr(args, f) for f in Settings.model_fields if getattr(args, f, None) is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as e:
        print(f"forewarn serve: invalid settings:\n{e}", file=sys.stderr)
        return 2
    if not (settings.bundle / "bundle.json").is_file():
        print(f"forewarn serve: no bundle at {settings.bundle} (bundle.json missing). Train one with "
              "`forewarn train-narrator`, or pass --bundle DIR / FOREWARN_BUNDLE.", file=sys.stderr)
        return 2
    if settings.cpu_priority is not None:
        try:
            set_cpu_priority(settings.cpu_priority)
        except PermissionError:
            print(f"forewarn serve: cpu_priority {settings.cpu_priority} (below the current nice value "
                  f"{os.getpriority(os.PRIO_PROCESS, 0)}) needs root or CAP_SYS_NICE, e.g. "
                  "`docker run --cap-add SYS_NICE`", file=sys.stderr)
            return 2
    configure(args.log_level, args.log_format)
    app = create_server(settings)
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
