"""Reading a REST scan upload: a size-bounded body, then points by content type.

Accepted: the codec payload (application/x-soar-scan, or application/octet-stream without
`?format=`), a plain file (application/octet-stream + `?format=bin|pcd|ply|npy`, or
application/x-pcd | x-ply | x-kitti-bin | x-npy), multipart upload (field `scan`, the format
from the file name's suffix; no known suffix means a codec payload) and JSON
`{"points": [[x, y, z], ...]}`.
"""

from __future__ import annotations

import json
from collections.abc import AsyncGenerator
from pathlib import PurePath

import numpy as np
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import Request

from soar_service.errors import ServiceError, invalid
from soar_service.localizer import FILE_CONTENT_TYPES, FILE_FORMATS, Localizer

SCAN_CONTENT_TYPE = "application/x-soar-scan"


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refused with 413 as soon as it is known to pass `limit` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            size = int(declared)
        except ValueError as exc:
            raise invalid(f"bad Content-Length {declared!r}") from exc
        if size > limit:
            raise ServiceError(
                "PAYLOAD_TOO_LARGE", f"body of {size} bytes is over the limit of {limit} bytes"
            )
    chunks, total = [], 0
    async for chunk in request.stream():  # chunked uploads have no Content-Length: count them
        total += len(chunk)
        if total > limit:
            raise ServiceError("PAYLOAD_TOO_LARGE", f"body is over the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def _json_points(body: bytes) -> object:
    try:
        doc = json.loads(body)
    except (ValueError, UnicodeDecodeError) as exc:
        raise invalid(f"bad JSON: {exc}") from exc
    if not isinstance(doc, dict) or "points" not in doc:
        raise invalid('JSON body must be an object {"points": [[x, y, z], ...]}')
    pts = doc["points"]
    if not isinstance(pts, list):
        raise invalid('"points" must be a list of [x, y, z]')
    if pts and not all(isinstance(p, list) and len(p) == 3 for p in pts):
        raise invalid('"points" must be a list of [x, y, z] triples')
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3) if pts else np.zeros((0, 3))


def format_from_filename(name: str | None) -> str | None:
    suffix = PurePath(name or "").suffix.lower().lstrip(".")
    return suffix if suffix in FILE_FORMATS else None


async def points_from_request(
    request: Request, body: bytes, localizer: Localizer, fmt: str | None
) -> np.ndarray:
    """Decode the body by its content type; parsing runs off the event loop."""
    ctype = (request.headers.get("content-type") or "").split(";")[0].strip().lower()
    if fmt is not None and fmt not in FILE_FORMATS:
        raise invalid(f"unknown format {fmt!r}: expected one of {', '.join(FILE_FORMATS)}")
    if ctype == SCAN_CONTENT_TYPE or (ctype == "application/octet-stream" and fmt is None):
        return await run_in_threadpool(localizer.decode_payload, body)
    if ctype == "application/octet-stream":
        return await run_in_threadpool(localizer.decode_file, body, fmt)
    if ctype in FILE_CONTENT_TYPES:
        return await run_in_threadpool(localizer.decode_file, body, FILE_CONTENT_TYPES[ctype])
    if ctype == "application/json":
        pts = await run_in_threadpool(_json_points, body)
        return await run_in_threadpool(localizer.check_points, pts)
    if ctype == "multipart/form-data":
        return await _multipart_points(request, body, localizer, fmt)
    accepted = [
        SCAN_CONTENT_TYPE,
        "application/octet-stream",
        *FILE_CONTENT_TYPES,
        "application/json",
        "multipart/form-data",
    ]
    raise invalid(f"unsupported content type {ctype or '(none)'!r}: use one of {', '.join(accepted)}")


async def _multipart_points(
    request: Request, body: bytes, localizer: Localizer, fmt: str | None
) -> np.ndarray:
    async def stream() -> AsyncGenerator[bytes, None]:
        yield body

    try:
        parser = MultiPartParser(
            request.headers, stream(), max_files=1, max_fields=8, max_part_size=len(body) + 1
        )
        form = await parser.parse()
    except MultiPartException as exc:
        raise invalid(f"bad multipart body: {exc.message}") from exc
    upload = form.get("scan")
    if not isinstance(upload, UploadFile):
        raise invalid("multipart upload needs a file field named 'scan'")
    data = await upload.read()
    fmt = fmt or format_from_filename(upload.filename)
    if fmt is None:
        return await run_in_threadpool(localizer.decode_payload, data)
    return await run_in_threadpool(localizer.decode_file, data, fmt)
