"""Reading a REST scan upload: a size-bounded body, then points by content type.

Accepted: the codec payload (application/x-soar-scan, or application/octet-stream without
`?format=`), a ROS PointCloud2 buffer (application/x-ros-pointcloud2+zstd, decoded by the
same `soar_client.codec.decode_scan` that reads gRPC's `Scan.content_type`), a plain file
(application/octet-stream + `?format=bin|pcd|ply|npy`, or application/x-pcd | x-ply |
x-kitti-bin | x-npy), multipart upload (field `scan`, the format from the file name's
suffix; no known suffix means a codec payload) and JSON
`{"points": [[x, y, z], ...], "gravity": {"down": [x, y, z], "sigma_deg": 1.0},
"pose_prior": {"position": [x, y, z], "sigma_m": 10.0}, "motion": {"angular": [..], "velocity": [..]}}`.
Beside a binary body the priors come as query parameters or headers (`soar_service.wire`);
given twice (body and query, or query and header) is a 400.

JSON is read strictly: every coordinate a JSON number (not a boolean or a string), each
point exactly three of them, and any input that breaks the parser (nesting too deep, a
number too large) an INVALID_ARGUMENT, never a 500.
"""

from __future__ import annotations

import json
import time
from collections.abc import AsyncGenerator
from pathlib import PurePath

import numpy as np
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect, Request

from soar_service.errors import ServiceError, invalid
from soar_service.localizer import FILE_CONTENT_TYPES, FILE_FORMATS, Localizer, Scan, elapsed_ms
from soar_service.wire.priors import Priors

SCAN_CONTENT_TYPE = "application/x-soar-scan"
ROS_CONTENT_TYPE = "application/x-ros-pointcloud2+zstd"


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
    try:
        async for chunk in request.stream():  # chunked uploads have no Content-Length: count them
            total += len(chunk)
            if total > limit:
                raise ServiceError("PAYLOAD_TOO_LARGE", f"body is over the limit of {limit} bytes")
            chunks.append(chunk)
    except ClientDisconnect as exc:  # gone, or cut off by the body timeout: nobody to answer
        raise ServiceError("CANCELLED", "the client disconnected before the body was complete") from exc
    return b"".join(chunks)


def _no_constants(name: str) -> float:
    raise invalid(f"bad JSON: {name} is not a number JSON allows")


def _json_doc(body: bytes) -> dict:
    try:
        doc = json.loads(body, parse_constant=_no_constants)
    except RecursionError:
        raise invalid("bad JSON: nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:  # ServiceError is no ValueError: it passes
        raise invalid(f"bad JSON: {exc}") from None
    if not isinstance(doc, dict) or "points" not in doc:
        raise invalid('JSON body must be an object {"points": [[x, y, z], ...]}')
    return doc


def _json_points(doc: dict) -> np.ndarray:
    pts = doc["points"]
    if not isinstance(pts, list):
        raise invalid('"points" must be a list of [x, y, z]')
    for i, p in enumerate(pts):
        # type() not isinstance(): True is an int to isinstance, and no coordinate.
        if type(p) is not list or len(p) != 3 or not all(type(v) in (int, float) for v in p):
            raise invalid(f'"points"[{i}] is not [x, y, z] with three numbers: {json.dumps(p)[:80]}')
    try:
        return np.asarray(pts, dtype=np.float64).reshape(-1, 3) if pts else np.zeros((0, 3))
    except OverflowError:  # an integer with hundreds of digits
        raise invalid('"points" has a coordinate out of range') from None


def _json_scan(body: bytes) -> tuple[np.ndarray, Priors]:
    doc = _json_doc(body)
    priors = Priors.from_json(doc)
    return _json_points(doc), priors


def format_from_filename(name: str | None) -> str | None:
    suffix = PurePath(name or "").suffix.lower().lstrip(".")
    return suffix if suffix in FILE_FORMATS else None


async def read_scan(request: Request, localizer: Localizer, fmt: str | None, limit: int) -> Scan:
    """The body (at most ``limit`` bytes), its points and the priors the request carries (the
    JSON body's, and the query's and headers' beside it)."""
    body = await read_body(request, limit)
    t0 = time.monotonic()
    ctype = (request.headers.get("content-type") or "").split(";")[0].strip().lower()
    outside = Priors.beside_body(request.query_params, request.headers)
    if ctype == "application/json":
        pts, inside = await run_in_threadpool(_json_scan, body)
        points, priors = await run_in_threadpool(localizer.check_points, pts), inside.merged(outside)
    else:
        points, priors = await points_from_request(request, body, localizer, fmt, ctype), outside
    return Scan(points, None, priors, elapsed_ms(t0))


async def points_from_request(
    request: Request, body: bytes, localizer: Localizer, fmt: str | None, ctype: str
) -> np.ndarray:
    """Decode the body by its content type ``ctype`` (read_scan's); parsing runs off the event loop."""
    if fmt is not None and fmt not in FILE_FORMATS:
        raise invalid(f"unknown format {fmt!r}: expected one of {', '.join(FILE_FORMATS)}")
    if ctype == SCAN_CONTENT_TYPE or (ctype == "application/octet-stream" and fmt is None):
        return await run_in_threadpool(localizer.decode_payload, body)
    if ctype == ROS_CONTENT_TYPE:  # the decoder gRPC's Scan.content_type reaches too
        return await run_in_threadpool(localizer.decode_payload, body, ROS_CONTENT_TYPE)
    if ctype == "application/octet-stream" and fmt is not None:
        return await run_in_threadpool(localizer.decode_file, body, fmt)
    if ctype in FILE_CONTENT_TYPES:
        return await run_in_threadpool(localizer.decode_file, body, FILE_CONTENT_TYPES[ctype])
    if ctype == "multipart/form-data":
        return await _multipart_points(request, body, localizer, fmt)
    accepted = [
        SCAN_CONTENT_TYPE,
        ROS_CONTENT_TYPE,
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
