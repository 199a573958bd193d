"""forewarn-client: the thin robot client of the FOREWARN steering service (HTTP and zenoh; no torch)."""

from forewarn_wire.codec import CodecError, decode_msgpack, encode_msgpack, read_request_file, write_request_file

from .client import Client, ServerError, TransportError
from .steered import SteeredPolicy

__all__ = ["Client", "ServerError", "TransportError", "CodecError", "encode_msgpack", "decode_msgpack",
           "read_request_file", "write_request_file", "SteeredPolicy"]
__version__ = "0.1.0"
