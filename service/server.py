"""The served process: one engine with its two transports side by side, HTTP (service.app, whose
lifespan loads the bundle) and zenoh (service.zenoh_bridge), both passing the same gates."""

from __future__ import annotations

from fastapi import FastAPI

from .app import create_app
from .engine import Engine
from .settings import Settings


def create_server(settings: Settings | None = None, bundle=None, engine: Engine | None = None,
                  zenoh_transport=None) -> FastAPI:
    """The HTTP app, with the zenoh bridge opened beside it when settings.zenoh is on (`zenoh_transport`
    replaces the bridge, for tests that fault it)."""
    if zenoh_transport is None:
        from .zenoh_bridge import ZenohBridge  # imports zenoh: only where it is served

        zenoh_transport = ZenohBridge
    return create_app(settings, bundle, engine, zenoh_transport)
