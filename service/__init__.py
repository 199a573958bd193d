"""FOREWARN inference service: HTTP and zenoh frontends over a batching engine."""

__version__ = "0.1.0"
API_VERSION = "1"
