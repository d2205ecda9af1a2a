"""A ROS-shaped scan payload: a ``sensor_msgs/PointCloud2`` buffer, zstd-compressed.

Content type ``application/x-ros-pointcloud2+zstd``, so a ROS 2 node can forward the cloud
it already has, fields and padding as they are. Layout (little-endian):

    offset  size  field
    0       4     magic b"PC2Z"
    4       1     version (1)
    5       1     is_bigendian (0; a big-endian cloud is refused)
    6       2     number of fields F (at most 64)
    8       4     height (1 for an unorganized cloud)
    12      4     width
    16      4     point_step (bytes per point)
    20      4     row_step (bytes per row, >= width * point_step)
    24      ...   F fields: name length (u8), name (ASCII), offset (u32), datatype (u8, the
                  PointField constants: 1 INT8 .. 6 UINT32, 7 FLOAT32, 8 FLOAT64), count (u32)
    ...     ...   one zstd frame of the data, declaring its size: height * row_step bytes
                  (at most 128 MiB)

Fields ``x``, ``y``, ``z`` (FLOAT32 or FLOAT64) are required. The per-point time is the
first field named ``t``, ``time``, ``timestamp``, ``offset_time`` or ``time_offset``:
integer fields are nanoseconds (Ouster's ``t``, Livox's ``offset_time``), as are floating ones
spanning more than a sweep could in seconds (Livox's ``timestamp``), others seconds; a clock's
stamps (past a sweep's length: epoch, since boot) are made relative to the earliest point, so
the times are seconds within the sweep. Points with a non-finite coordinate or exactly at
the origin (no return) are dropped, with their times.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from typing import Any

import numpy as np

from soar_client import codec_bits as bits
from soar_client.codec_bits import CodecError, DecodedScan

CONTENT_TYPE = "application/x-ros-pointcloud2+zstd"
MAGIC = b"PC2Z"
VERSION = 1
_HEAD = struct.Struct("<4sBBHIIII")
_FIELD_TAIL = struct.Struct("<IBI")
MAX_FIELDS = 64
MAX_POINT_STEP = 4096
# The most a payload may inflate to: 400,000 points of 256 bytes with room to spare (a
# driver's cloud is some 6 MB); a small payload declaring more is refused before allocating.
MAX_DATA_BYTES = 128 * 1024 * 1024
TIME_FIELDS = ("t", "time", "timestamp", "offset_time", "time_offset")
# PointField datatypes -> numpy.
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_SWEEP_S = 10.0  # > any sweep (spinning 0.05-0.2 s, Livox 0.1 s): times past it a clock's, a span ns


def encode_buffer(
    data: bytes,
    fields: Iterable[tuple[str, int, int, int]],
    *,
    width: int,
    height: int = 1,
    point_step: int,
    row_step: int | None = None,
    is_bigendian: bool = False,
    level: int = 3,
) -> bytes:
    """A PointCloud2's parts -> payload. ``fields`` are (name, offset, datatype, count)."""
    row_step = width * point_step if row_step is None else row_step
    if is_bigendian:
        raise CodecError("big-endian PointCloud2 data is not supported; convert it to little-endian")
    flist = list(fields)
    if len(flist) > MAX_FIELDS:
        raise CodecError(f"{len(flist)} fields, more than {MAX_FIELDS}")
    if len(data) != height * row_step:
        raise CodecError(f"data is {len(data)} bytes, height * row_step is {height * row_step}")
    head = _HEAD.pack(MAGIC, VERSION, 0, len(flist), height, width, point_step, row_step)
    parts = [head]
    for name, offset, datatype, count in flist:
        raw = name.encode("ascii")
        if not 0 < len(raw) < 256:
            raise CodecError(f"field name {name!r} must be 1 to 255 ASCII characters")
        parts.append(bytes([len(raw)]) + raw + _FIELD_TAIL.pack(offset, datatype, count))
    return b"".join(parts) + bits.compress(bytes(data), level)


def encode(points: np.ndarray, times: np.ndarray | None = None, *, level: int = 3) -> bytes:
    """(N, 3) points [+ (N,) seconds] -> a payload with float32 fields x, y, z [, t]."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CodecError(f"points must have shape (N, 3), got {pts.shape}")
    names = ["x", "y", "z"] + ([] if times is None else ["t"])
    rec = np.zeros(len(pts), dtype=[(n, "<f4") for n in names])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if times is not None:
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        if t.shape != (len(pts),):
            raise CodecError(f"times must hold one value per point ({len(pts)}), got {t.size}")
        rec["t"] = t
    fields = [(n, 4 * i, 7, 1) for i, n in enumerate(names)]
    return encode_buffer(rec.tobytes(), fields, width=len(pts), point_step=rec.dtype.itemsize, level=level)


def from_message(msg: Any, *, level: int = 3) -> bytes:
    """A ``sensor_msgs/PointCloud2`` (rclpy's, or one decoded from a bag) -> payload."""
    fields = [(f.name, int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields]
    return encode_buffer(
        bytes(msg.data),
        fields,
        width=int(msg.width),
        height=int(msg.height),
        point_step=int(msg.point_step),
        row_step=int(msg.row_step),
        is_bigendian=bool(msg.is_bigendian),
        level=level,
    )


def _read_fields(payload: bytes, count: int) -> tuple[dict[str, tuple[int, int, int]], int]:
    fields: dict[str, tuple[int, int, int]] = {}
    off = _HEAD.size
    for _ in range(count):
        if off >= len(payload):
            raise CodecError("PointCloud2 field list is truncated")
        n = payload[off]
        end = off + 1 + n + _FIELD_TAIL.size
        if n == 0 or end > len(payload):
            raise CodecError("PointCloud2 field list is truncated or has an empty name")
        try:
            name = bytes(payload[off + 1 : off + 1 + n]).decode("ascii")
        except UnicodeDecodeError as exc:
            raise CodecError("PointCloud2 field name is not ASCII") from exc
        offset, datatype, cnt = _FIELD_TAIL.unpack_from(payload, off + 1 + n)
        fields.setdefault(name, (offset, datatype, cnt))  # the first of a repeated name counts
        off = end
    return fields, off


def decode(payload: bytes, *, max_points: int, max_bytes: int) -> Any:
    """Payload -> ``soar_client.codec.DecodedScan``; every declared size checked first."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise CodecError(f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > max_bytes:
        raise CodecError(f"payload of {len(payload)} bytes exceeds the limit of {max_bytes}")
    if len(payload) < _HEAD.size:
        raise CodecError(
            f"payload of {len(payload)} bytes is shorter than the {_HEAD.size}-byte PointCloud2 header"
        )
    magic, version, bigendian, nfields, height, width, point_step, row_step = _HEAD.unpack_from(payload, 0)
    if magic != MAGIC:
        raise CodecError(f"bad magic {bytes(magic)!r}; not a PointCloud2 payload ({CONTENT_TYPE})")
    if version != VERSION:
        raise CodecError(f"unsupported PointCloud2 payload version {version}; this decoder reads {VERSION}")
    if bigendian:
        raise CodecError("big-endian PointCloud2 data is not supported")
    if nfields > MAX_FIELDS:
        raise CodecError(f"PointCloud2 declares {nfields} fields, more than {MAX_FIELDS}")
    if height * width > max_points:
        raise CodecError(
            f"PointCloud2 declares {height} x {width} points, more than the limit of {max_points}"
        )
    if not 0 < point_step <= MAX_POINT_STEP:
        raise CodecError(f"point_step {point_step} is not in [1, {MAX_POINT_STEP}]")
    if row_step < width * point_step or row_step > width * point_step + MAX_POINT_STEP:
        raise CodecError(f"row_step {row_step} does not fit {width} points of {point_step} bytes")
    if height * row_step > MAX_DATA_BYTES:
        raise CodecError(
            f"PointCloud2 declares {height * row_step} bytes of data, more than {MAX_DATA_BYTES}"
        )
    fields, body_at = _read_fields(payload, nfields)
    layout = _layout(fields, point_step)
    data = bits.decompress(bytes(payload[body_at:]), height * row_step)
    return cloud_from_buffer(data, layout, height, width, point_step, row_step)


def _layout(
    fields: dict[str, tuple[int, int, int]], point_step: int
) -> list[tuple[str, tuple[int, int, int]]]:
    """x, y, z and the time field (if any) with their (offset, datatype, count), checked."""
    layout: list[tuple[str, tuple[int, int, int]]] = []
    for axis in ("x", "y", "z"):
        if axis not in fields:
            raise CodecError(f"PointCloud2 has no {axis!r} field (has {', '.join(fields) or 'none'})")
        layout.append((axis, fields[axis]))
    time_name = next((n for n in TIME_FIELDS if n in fields), None)
    if time_name is not None:
        layout.append((time_name, fields[time_name]))
    for name, (offset, datatype, cnt) in layout:
        if datatype not in DATATYPES or (name in "xyz" and datatype not in (7, 8)):
            raise CodecError(f"PointCloud2 field {name!r} has an unsupported datatype {datatype}")
        if cnt < 1 or offset + np.dtype(DATATYPES[datatype]).itemsize > point_step:
            raise CodecError(f"PointCloud2 field {name!r} does not fit in point_step {point_step}")
    return layout


def cloud_from_buffer(
    data: bytes,
    layout: list[tuple[str, tuple[int, int, int]]],
    height: int,
    width: int,
    point_step: int,
    row_step: int,
) -> Any:
    """A PointCloud2's data (``height * row_step`` bytes) -> ``DecodedScan``."""
    if not 0 < point_step <= MAX_POINT_STEP or row_step < width * point_step:
        raise CodecError(f"point_step {point_step} and row_step {row_step} do not fit {width} points")
    if len(data) != height * row_step:
        raise CodecError(f"PointCloud2 data is {len(data)} bytes, height * row_step is {height * row_step}")
    time_name = layout[3][0] if len(layout) > 3 else None
    dtype = np.dtype(
        {
            "names": [n for n, _ in layout],
            "formats": ["<" + DATATYPES[f[1]] for _, f in layout],
            "offsets": [f[0] for _, f in layout],
            "itemsize": point_step,
        }
    )
    rows = np.frombuffer(data, np.uint8).reshape(height, row_step)[:, : width * point_step]
    rec = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    with np.errstate(invalid="ignore", over="ignore"):  # signalling NaNs: dropped below
        xyz = np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)
    keep = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)
    with np.errstate(over="ignore"):
        pts = xyz[keep].astype(np.float32)
    if not np.isfinite(pts).all():  # finite float64 past float32's range
        raise CodecError("decoded points contain NaN or inf")
    times = None
    if time_name is not None:
        raw_t = rec[time_name][keep]
        with np.errstate(invalid="ignore", over="ignore"):
            t = raw_t.astype(np.float64)
        if not np.isfinite(t).all():
            raise CodecError(f"PointCloud2 field {time_name!r} holds NaN or inf")
        if raw_t.dtype.kind != "f" or (len(t) and np.ptp(t) > _SWEEP_S):
            t = t * 1e-9
        # Made relative, not refused: a clock's stamps would pass for times within the sweep
        # (991.6 s since boot) or overflow the time channel, and its first point is 0 on any clock.
        if len(t) and np.abs(t).max() > _SWEEP_S:
            t = t - t.min()
        times = t.astype(np.float32)
    return DecodedScan(pts, times)


def message_cloud(msg: Any) -> Any:
    """A decoded ``sensor_msgs/PointCloud2`` message (rclpy's, or from a bag) -> ``DecodedScan``."""
    if bool(msg.is_bigendian):
        raise CodecError("big-endian PointCloud2 data is not supported")
    fields: dict[str, tuple[int, int, int]] = {}
    for f in msg.fields:
        fields.setdefault(str(f.name), (int(f.offset), int(f.datatype), int(f.count)))
    point_step = int(msg.point_step)
    layout = _layout(fields, point_step)
    return cloud_from_buffer(
        bytes(msg.data), layout, int(msg.height), int(msg.width), point_step, int(msg.row_step)
    )
