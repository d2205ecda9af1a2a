"""Light SOAR client for drones: scan codec, gRPC client and CLI.

``Client`` / ``AsyncClient`` localize scans against a SOAR server; ``codec`` is the scan
wire format shared with the server; ``names`` is the rule for map ids and versions. None
of them needs torch, open3d or onnxruntime.

The names below load on first use (PEP 562), so ``import soar_client.names`` or
``soar_client.codec`` does not start gRPC: the map packages and the service import those
two alone.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from soar_client.aio import AsyncClient
    from soar_client.client import Client
    from soar_client.codec import CodecError, decode, encode, encode_range_image, peek_header
    from soar_client.errors import (
        AuthError,
        BadScanError,
        DeadlineError,
        OverloadedError,
        PreconditionError,
        SoarError,
        UnavailableError,
        UnknownMapError,
    )
    from soar_client.options import ClientOptions
    from soar_client.results import LocalizeResult, MapInfo, StreamItem, Timings

# public name (__all__) -> the module that defines it
_HOMES = {
    "AsyncClient": "aio",
    "Client": "client",
    "ClientOptions": "options",
    **dict.fromkeys(["CodecError", "decode", "encode", "encode_range_image", "peek_header"], "codec"),
    **dict.fromkeys(
        [
            "AuthError",
            "BadScanError",
            "DeadlineError",
            "OverloadedError",
            "PreconditionError",
            "SoarError",
            "UnavailableError",
            "UnknownMapError",
        ],
        "errors",
    ),
    **dict.fromkeys(["LocalizeResult", "MapInfo", "StreamItem", "Timings"], "results"),
}


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        try:  # a submodule: `import soar_client; soar_client.codec`
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise  # the submodule exists but a dependency of it is missing
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_HOMES])


__all__ = [
    "AsyncClient",
    "AuthError",
    "BadScanError",
    "Client",
    "ClientOptions",
    "CodecError",
    "DeadlineError",
    "LocalizeResult",
    "MapInfo",
    "OverloadedError",
    "PreconditionError",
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
