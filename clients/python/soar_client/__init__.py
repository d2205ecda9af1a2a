"""Light SOAR client for drones: scan codec, gRPC client and CLI.

``Client`` / ``AsyncClient`` localize scans against a SOAR server; ``codec`` is the scan
wire format shared with the server. Neither needs torch, open3d or onnxruntime.
"""

from soar_client.aio import AsyncClient
from soar_client.client import Client
from soar_client.codec import CodecError, decode, encode, encode_range_image, peek_header
from soar_client.errors import (
    AuthError,
    BadScanError,
    DeadlineError,
    OverloadedError,
    SoarError,
    UnavailableError,
    UnknownMapError,
)
from soar_client.results import LocalizeResult, MapInfo, StreamItem, Timings

__all__ = [
    "AsyncClient",
    "AuthError",
    "BadScanError",
    "Client",
    "CodecError",
    "DeadlineError",
    "LocalizeResult",
    "MapInfo",
    "OverloadedError",
    "SoarError",
    "StreamItem",
    "Timings",
    "UnavailableError",
    "UnknownMapError",
    "decode",
    "encode",
    "encode_range_image",
    "peek_header",
]
