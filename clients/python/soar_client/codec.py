"""The scan codec: one implementation for the drone client and the server.

A payload is a fixed 28-byte header, an encoding-specific parameter block and a body
(layout in docs/client.md). Encodings:

- ``raw-f32``: little-endian float32 x, y, z per point.
- ``zstd-q``: points quantized to ``step`` metres. The encoder keeps the order given (a
  sensor's order along each beam is smooth, often smooth enough for second differences)
  or sorts along a Morton (z-order) curve so neighbours in the stream are neighbours in
  space (or lexicographically, which suits sparse random clouds), whichever leaves the
  smallest residuals; the residuals are zigzag-mapped, split
  into byte planes (the high planes of small numbers are almost all zero) and zstd'd. The
  point order is not necessarily kept; the set of points is.
- ``range-image``: an organized spinning-LiDAR scan as a beams x columns image of ranges
  quantized to ``step``, with the beam elevations, the column azimuths and the mount
  rotation in the parameters. The body is an occupancy bitmap and the filled cells'
  ranges as second differences along each beam, byte-planed and zstd'd.
- ``sensor-range``: a real sensor's organized scan as its range channel alone, rebuilt
  through the sensor's own intrinsics (``soar_client.sensor_image``: per-beam directions
  and origin offsets, encoder angle, pixel shift), which travel once and are then named
  by a sensor id the decoder caches; the ranges are coded by ``soar_client.range_coder``.
  Optional reflectivity and per-column times ride along.

A ROS ``PointCloud2`` buffer is a content type of its own (``soar_client.pointcloud2``);
``decode_scan`` reads both.

Any encoding may carry a per-point time channel (``FLAG_TIMES``): seconds within the sweep
as ticks of a stated step (1 us by default), in the decoded points' order, as second
differences (a sensor fires at a steady rate), byte-planed and zstd'd after the points.
``decode_scan`` returns both; ``decode`` the points alone.

The decoder trusts nothing: every declared size is checked against the payload length
and the caller's limits before anything is allocated or decompressed.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from soar_client import codec_bits as bits
from soar_client import range_coder, sensor_image
from soar_client.codec_bits import CodecError, DecodedScan
from soar_client.sensor_image import SENSORS, SensorCache, SensorIntrinsics, UnknownSensorError  # noqa: F401

MAGIC = b"SOAR"
VERSION = 1
ENCODINGS = ("raw-f32", "zstd-q", "range-image", "sensor-range")
_ENCODING_IDS = {name: i for i, name in enumerate(ENCODINGS)}

# magic, version, encoding id, flags, num_points, step (float64), params length, body length
_HEADER = struct.Struct("<4sBBHIdII")
HEADER_BYTES = _HEADER.size  # 28

# Range-image parameters: beams, columns, then elevations and azimuths.
_RI_DIMS = struct.Struct("<II")
_RI_UNIFORM = struct.Struct("<dd")  # first azimuth, azimuth increment (radians)
_RI_ROTATION = struct.Struct("<9d")  # row-major 3x3: sensor frame <- LiDAR frame

FLAG_WIDE = 0x1  # range-image cells are uint32 instead of uint16
FLAG_UNIFORM_AZIMUTH = 0x2  # range-image azimuths are az0 + j * daz instead of a table
FLAG_ROTATED = 0x4  # range-image points are R @ p_lidar, R carried in the parameters
FLAG_SECOND_ORDER = 0x8  # zstd-q deltas are second differences (smooth sensor order)
FLAG_TIMES = 0x10  # a per-point time channel follows the points (any encoding)
FLAG_INTRINSICS = 0x20  # sensor-range: the sensor's intrinsics block follows its id
FLAG_COLUMN_TIMES = 0x40  # sensor-range: the time channel holds one time per firing column
FLAG_REFLECTIVITY = 0x80  # sensor-range: a reflectivity byte per point follows the ranges
_KNOWN_FLAGS = (
    FLAG_WIDE
    | FLAG_UNIFORM_AZIMUTH
    | FLAG_ROTATED
    | FLAG_SECOND_ORDER
    | FLAG_TIMES
    | FLAG_INTRINSICS
    | FLAG_COLUMN_TIMES
    | FLAG_REFLECTIVITY
)
# sensor-range parameters: sensor id, beams, columns, range body bytes, reflectivity bytes.
_SR_PARAMS = struct.Struct("<QIIII")
# Range steps just under 2 cm: every point within 1 cm of the sensor's own (half a step, plus
# float32 rounding), >= 20x against float32 on an OS1-128 frame.
DEFAULT_SENSOR_STEP = 0.0199

# The time channel's descriptor, first in the parameters when FLAG_TIMES is set: the time
# step (seconds per tick) and the byte length of the time body, which ends the payload.
_TIMES = struct.Struct("<dI")
DEFAULT_TIME_STEP = 1e-6  # 1 us: far below any sweep's motion that matters, 2147 s of range

# Content types of a scan on the wire (REST Content-Type, gRPC Scan.content_type).
SCAN_CONTENT_TYPE = "application/x-soar-scan"
ROS_CONTENT_TYPE = "application/x-ros-pointcloud2+zstd"  # soar_client.pointcloud2
ROS_CONTENT_TYPES = (ROS_CONTENT_TYPE,)

DEFAULT_MAX_POINTS = 400_000
DEFAULT_MAX_BYTES = 32 * 1024 * 1024
DEFAULT_MAX_CELLS = 1 << 21
_MORTON_BITS = 21  # per axis: 2^21 steps of 1 cm is 21 km, far past any sensor's range


@dataclass(frozen=True)
class Header:
    """What a payload declares about itself, read without decoding the body."""

    encoding: str
    version: int
    flags: int
    num_points: int
    step: float
    param_bytes: int
    body_bytes: int
    total_bytes: int
    beams: int = 0
    columns: int = 0
    time_step: float = 0.0  # seconds per tick of the time channel; 0 without one
    time_bytes: int = 0  # the time channel's share of the body
    sensor_id: int = 0  # sensor-range: the intrinsics' id
    range_bytes: int = 0  # sensor-range: the range channel's share of the body
    reflectivity_bytes: int = 0  # sensor-range: the reflectivity channel's share

    @property
    def has_times(self) -> bool:
        return bool(self.flags & FLAG_TIMES)

    @property
    def param_offset(self) -> int:
        """Where the encoding's own parameters start (after the time descriptor)."""
        return HEADER_BYTES + (_TIMES.size if self.has_times else 0)

    @property
    def point_body(self) -> slice:
        """The slice of the payload that holds the points' body (the time body follows it)."""
        start = HEADER_BYTES + self.param_bytes
        return slice(start, start + self.body_bytes - self.time_bytes)


# ---------------------------------------------------------------- helpers

_zigzag, _unzigzag, _shuffle, _unshuffle = bits.zigzag, bits.unzigzag, bits.shuffle, bits.unshuffle
_compress, _decompress, _differences = bits.compress, bits.decompress, bits.differences


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Put bit i of a 21-bit integer at bit 3i (the classic magic-number Morton spread)."""
    v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


def _spatial_order(q: np.ndarray) -> np.ndarray:
    """An order that visits neighbouring cells one after another: Morton when it fits."""
    g = q.astype(np.int64) - q.min(axis=0)
    if int(g.max(initial=0)) < (1 << _MORTON_BITS):
        code = _spread_bits(g[:, 0]) | (_spread_bits(g[:, 1]) << np.uint64(1))
        code |= _spread_bits(g[:, 2]) << np.uint64(2)
        return np.argsort(code, kind="stable")
    return np.lexsort((g[:, 2], g[:, 1], g[:, 0]))


def _residual_bits(d: np.ndarray) -> float:
    """About how many bits these residuals cost once coded."""
    return float(np.log2(np.abs(d) + 1.0).sum())


def _check_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CodecError(f"points must have shape (N, 3), got {pts.shape}")
    if not np.issubdtype(pts.dtype, np.number):
        raise CodecError(f"points must be numeric, got dtype {pts.dtype}")
    if pts.shape[0] >= 1 << 32:
        raise CodecError("too many points for one payload")
    pts = pts.astype(np.float32, copy=False)
    if not np.isfinite(pts).all():
        raise CodecError("points contain NaN or inf")
    return pts


def _check_step(step: float) -> float:
    step = float(step)
    if not math.isfinite(step) or step <= 0.0:
        raise CodecError(f"step must be a positive finite number of metres, got {step}")
    return step


def _quantize(values: np.ndarray, step: float, lo: int, hi: int, what: str, unit: str = "m") -> np.ndarray:
    q = np.rint(values.astype(np.float64) / step)
    if q.size and (q.min() < lo or q.max() > hi):
        raise CodecError(f"{what} do not fit the quantizer at step {step} {unit}; use a larger step")
    return q.astype(np.int64)


def _pack(
    encoding: str,
    flags: int,
    num_points: int,
    step: float,
    params: bytes,
    body: bytes,
    time_channel: tuple[float, bytes] | None = None,
) -> bytes:
    if time_channel is not None:
        time_step, time_body = time_channel
        flags |= FLAG_TIMES
        params = _TIMES.pack(time_step, len(time_body)) + params
        body = body + time_body
    head = _HEADER.pack(
        MAGIC, VERSION, _ENCODING_IDS[encoding], flags, num_points, step, len(params), len(body)
    )
    return head + params + body


# ---------------------------------------------------------------- time channel


def check_times(times: object, count: int) -> np.ndarray:
    """(count,) finite float64 seconds, or CodecError."""
    t = np.asarray(times)
    if not np.issubdtype(t.dtype, np.number):
        raise CodecError(f"times must be numeric, got dtype {t.dtype}")
    t = t.astype(np.float64, copy=False).reshape(-1)
    if t.shape != (count,):
        raise CodecError(f"times must hold one value per point ({count}), got {t.size}")
    if not np.isfinite(t).all():
        raise CodecError("times contain NaN or inf")
    return t


def encode_times(times: np.ndarray, time_step: float, level: int) -> tuple[float, bytes]:
    """Per-point times -> (time step, body): ticks of ``time_step`` seconds as second
    differences (a sensor fires at a steady rate, so they are mostly zero), zigzag, byte
    planes, zstd. The times keep the points' order on the wire."""
    time_step = float(time_step)
    if not math.isfinite(time_step) or time_step <= 0.0:
        raise CodecError(f"time_step must be a positive finite number of seconds, got {time_step}")
    ticks = _quantize(times, time_step, -(2**31) + 1, 2**31 - 1, "times", unit="s")
    resid = bits.wrap_int32(bits.differences(ticks, 2))
    return time_step, _compress(_shuffle(_zigzag(resid)), level)


def decode_times(body: bytes, count: int, time_step: float) -> np.ndarray:
    raw = _decompress(body, 4 * count)
    ticks = _unzigzag(_unshuffle(raw, np.dtype(np.uint32), count)).astype(np.int64)
    ticks = np.cumsum(np.cumsum(ticks))
    ticks = (ticks + 2**31) % 2**32 - 2**31
    return (ticks.astype(np.float64) * time_step).astype(np.float32)


def _time_channel(times: object, count: int, time_step: float, level: int) -> tuple[float, bytes] | None:
    return None if times is None else encode_times(check_times(times, count), time_step, level)


# ---------------------------------------------------------------- encode


def encode(
    points: np.ndarray,
    encoding: str = "zstd-q",
    *,
    step: float = 0.01,
    level: int = 3,
    elevations_rad: np.ndarray | None = None,
    azimuths_rad: np.ndarray | int | None = None,
    times: np.ndarray | None = None,
    time_step: float = DEFAULT_TIME_STEP,
) -> bytes:
    """Encode a scan. ``points`` is (N, 3); for ``range-image`` it may also be an organized
    (beams, columns, 3) array (empty cells all zero or NaN), whose beam and column angles
    are measured from the points unless given. ``times`` (one per point, or per cell of an
    organized scan) are seconds within the sweep, sent quantized to ``time_step``."""
    if encoding not in _ENCODING_IDS:
        raise CodecError(f"unknown encoding {encoding!r}; expected one of {', '.join(ENCODINGS)}")
    if encoding == "range-image":
        return _encode_organized(
            np.asarray(points), step, level, elevations_rad, azimuths_rad, times, time_step
        )
    if encoding not in ("raw-f32", "zstd-q"):
        raise CodecError(f"{encoding} is encoded by its own encoder (see soar_client.sensor_image)")
    pts = _check_points(points)
    n = pts.shape[0]
    t = None if times is None else check_times(times, n)
    if encoding == "raw-f32":
        return _pack(
            encoding, 0, n, 0.0, b"", pts.astype("<f4").tobytes(), _time_channel(t, n, time_step, level)
        )
    step = _check_step(step)
    q = _quantize(pts, step, -(2**31) + 1, 2**31 - 1, "points")
    flags = 0
    order: np.ndarray | None = None
    if n > 1:
        # A scan read in sensor order (along each beam) is often smoother than any curve,
        # smooth enough that second differences beat first ones; a shuffled cloud wants the
        # Morton sort. Keep the cheapest (bits estimated from the residuals, not compressed).
        spatial = _spatial_order(q)
        lex = np.lexsort((q[:, 2], q[:, 1], q[:, 0]))  # sparse random clouds: x deltas tiny
        d1 = np.diff(q, axis=0)
        options: list[tuple[float, np.ndarray | None, int]] = [
            (_residual_bits(np.diff(q[spatial], axis=0)), spatial, 0),
            (_residual_bits(np.diff(q[lex], axis=0)), lex, 0),
            (_residual_bits(d1), None, 0),
            (_residual_bits(np.diff(d1, axis=0)), None, FLAG_SECOND_ORDER),
        ]
        _, order, flags = min(options, key=lambda o: o[0])
    if order is not None:
        q = q[order]
        t = None if t is None else t[order]  # the times travel with their points
    residual = _differences(q, 2 if flags & FLAG_SECOND_ORDER else 1)
    # Modular int32 residuals are lossless whatever the spread (cumsum wraps back the same way).
    zz = _zigzag(bits.wrap_int32(residual))
    # Axis-major then byte planes: x's residuals, y's, z's, each split into 4 planes.
    body = _compress(_shuffle(np.ascontiguousarray(zz.T).reshape(-1)), level)
    return _pack(encoding, flags, n, step, b"", body, _time_channel(t, n, time_step, level))


def encode_range_image(
    ranges: np.ndarray,
    elevations_rad: np.ndarray,
    azimuths_rad: np.ndarray | int,
    step: float = 0.01,
    *,
    level: int = 3,
    azimuth0_rad: float = 0.0,
    rotation: np.ndarray | None = None,
    times: np.ndarray | None = None,
    time_step: float = DEFAULT_TIME_STEP,
) -> bytes:
    """Encode an organized scan given as ranges (beams, columns) in metres, 0 or NaN for an
    empty cell. ``azimuths_rad`` is one angle per column, or the number of columns for
    ``azimuth0_rad + j * 2 pi / columns``. Point (b, c) is ``R @ p`` with
    ``p = r * (cos(el_b) cos(az_c), cos(el_b) sin(az_c), sin(el_b))`` in the LiDAR's own
    frame and ``R`` the ``rotation`` into the sensor frame (a tilted mount; identity if None).
    ``times`` is (beams, columns) or one per filled cell (row-major), seconds."""
    step = _check_step(step)
    r = np.asarray(ranges, dtype=np.float64)
    if r.ndim != 2 or r.shape[0] == 0 or r.shape[1] == 0:
        raise CodecError(f"ranges must have shape (beams, columns), got {r.shape}")
    beams, columns = r.shape
    el = np.asarray(elevations_rad, dtype=np.float64).reshape(-1)
    if el.shape != (beams,) or not np.isfinite(el).all():
        raise CodecError(f"elevations_rad must be {beams} finite angles, got shape {el.shape}")
    flags = 0
    rot_params = b""
    if rotation is not None:
        rot = np.asarray(rotation, dtype=np.float64)
        if rot.shape != (3, 3) or not np.isfinite(rot).all():
            raise CodecError(f"rotation must be a finite 3x3 matrix, got shape {rot.shape}")
        if np.abs(rot @ rot.T - np.eye(3)).max() > 1e-6:
            raise CodecError("rotation must be orthonormal")
        if np.abs(rot - np.eye(3)).max() > 0.0:
            flags |= FLAG_ROTATED
            rot_params = _RI_ROTATION.pack(*rot.reshape(-1))
    if isinstance(azimuths_rad, int | np.integer):
        if int(azimuths_rad) != columns:
            raise CodecError(f"n_columns {azimuths_rad} does not match the ranges' {columns} columns")
        if not math.isfinite(azimuth0_rad):
            raise CodecError("azimuth0_rad must be finite")
        flags |= FLAG_UNIFORM_AZIMUTH
        az_params = _RI_UNIFORM.pack(float(azimuth0_rad), 2.0 * math.pi / columns)
    else:
        az = np.asarray(azimuths_rad, dtype=np.float64).reshape(-1)
        if az.shape != (columns,) or not np.isfinite(az).all():
            raise CodecError(f"azimuths_rad must be {columns} finite angles, got shape {az.shape}")
        az_params = az.astype("<f4").tobytes()
    empty = ~np.isfinite(r) | (r <= 0.0)
    q = _quantize(np.where(empty, 0.0, r), step, 0, 2**32 - 1, "ranges")
    wide, body = range_body(q, empty, level)
    flags |= FLAG_WIDE if wide else 0
    params = _RI_DIMS.pack(beams, columns) + rot_params + el.astype("<f4").tobytes() + az_params
    n = int((~empty).sum())
    cell_times = None if times is None else cell_values(times, empty, "times")
    return _pack("range-image", flags, n, step, params, body, _time_channel(cell_times, n, time_step, level))


def cell_values(values: object, empty: np.ndarray, what: str) -> np.ndarray:
    """Per-cell values of an organized scan, (beams, columns) or one per filled cell -> the
    filled cells' values in row-major order."""
    v = np.asarray(values)
    if v.shape == empty.shape:
        return v[~empty]
    if v.ndim == 1 and v.shape[0] == int((~empty).sum()):
        return v
    raise CodecError(f"{what} must be (beams, columns) {empty.shape} or one per filled cell, got {v.shape}")


def range_body(q: np.ndarray, empty: np.ndarray, level: int) -> tuple[bool, bytes]:
    """Quantized ranges (beams, columns) -> (wide cells?, body).

    The body is the occupancy bitmap (runs of sky compress to nothing), then the ranges of
    the filled cells in row-major order as second differences: along a beam the range
    changes almost linearly over the ground, so the residuals are mostly noise. Arithmetic
    is in the cell's own width, modular, so it is lossless whatever the jumps."""
    q = q.copy()
    # A real range that rounds to 0 would read as empty: keep it at one step.
    q[(~empty) & (q == 0)] = 1
    wide = bool(q.size and q.max() >= 1 << 16)
    dtype = np.uint32 if wide else np.uint16
    bitmap = np.packbits(~empty.reshape(-1)).tobytes()
    values = q[~empty].astype(dtype)
    resid = np.diff(np.diff(values, prepend=dtype(0)), prepend=dtype(0))
    return wide, _compress(bitmap + _shuffle(_zigzag_cells(resid, dtype)), level)


def _zigzag_cells(deltas: np.ndarray, dtype: type) -> np.ndarray:
    signed = deltas.view(np.int16 if dtype is np.uint16 else np.int32).astype(np.int64)
    bits = 16 if dtype is np.uint16 else 32
    return (((signed << 1) ^ (signed >> (bits - 1))) & ((1 << bits) - 1)).astype(dtype).reshape(-1)


def _unzigzag_cells(u: np.ndarray, dtype: type) -> np.ndarray:
    v = u.astype(np.int64)
    bits = 16 if dtype is np.uint16 else 32
    return ((v >> 1) ^ -(v & 1)) & ((1 << bits) - 1)


def _encode_organized(
    grid: np.ndarray,
    step: float,
    level: int,
    elevations_rad: np.ndarray | None,
    azimuths_rad: np.ndarray | int | None,
    times: np.ndarray | None = None,
    time_step: float = DEFAULT_TIME_STEP,
) -> bytes:
    """(B, C, 3) points -> range image; angles measured per beam and per column."""
    if grid.ndim != 3 or grid.shape[2] != 3 or grid.shape[0] == 0 or grid.shape[1] == 0:
        raise CodecError(
            f"range-image needs an organized (beams, columns, 3) scan, got shape {grid.shape}; "
            "use zstd-q for an unorganized cloud"
        )
    step = _check_step(step)
    g = grid.astype(np.float64)
    r = np.linalg.norm(g, axis=2)
    valid = np.isfinite(r) & (r > 0.0)
    if not valid.any():
        raise CodecError("organized scan has no valid point")
    g = np.where(valid[..., None], g, 0.0)
    rot = _spin_frame(g, r, valid) if elevations_rad is None and azimuths_rad is None else np.eye(3)
    gl = g @ rot  # into the LiDAR's own frame: p_lidar = R^T p
    with np.errstate(invalid="ignore", divide="ignore"):
        el_cell = np.arcsin(np.clip(gl[..., 2] / r, -1.0, 1.0))
        az_cell = np.arctan2(gl[..., 1], gl[..., 0])
    el = np.asarray(elevations_rad, np.float64) if elevations_rad is not None else _row_angle(el_cell, valid)
    az = azimuths_rad if azimuths_rad is not None else _column_azimuths(az_cell, valid)
    if times is not None:
        times = cell_values(times, ~valid, "times")
    payload = encode_range_image(
        np.where(valid, r, 0.0), el, az, step, level=level, rotation=rot, times=times, time_step=time_step
    )
    # The angles are shared per beam and per column: refuse a scan they do not describe.
    h = peek_header(payload, max_points=2**32, max_bytes=len(payload))
    el32, az32, rot32 = _range_angles(payload, h)
    r_q = np.rint(np.where(valid, r, 0.0) / step) * step
    err = np.abs(_ray_points(r_q, el32, az32, rot32) - g)[valid].max()
    if err > step / 2 + 1e-4 * step + 2e-7 * float(r[valid].max()):
        raise CodecError(f"scan is not on fixed beam/column angles (error {err:.4f} m > step/2); use zstd-q")
    return payload


def _spin_frame(g: np.ndarray, r: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The LiDAR's frame in the points' frame, measured from an organized scan.

    Every beam sweeps a cone about the spin axis a (u . a = sin(elevation) along a row), so
    a is the direction across which the row-centred unit rays vary least. Column 0 fixes x.
    Returns R with columns (x, y, a): p = R @ p_lidar. Identity when the rows are too few."""
    u = np.where(valid[..., None], g / np.where(valid, r, 1.0)[..., None], 0.0)
    # Pooled scatter of the row-centred rays: sum over rows of sum (u - m_b)(u - m_b)^T
    # = sum u u^T - sum_b n_b m_b m_b^T, over the rows with at least 3 returns.
    n_b = valid.sum(axis=1)
    rows = n_b >= 3
    if not rows.any():
        return np.eye(3)
    used = valid & rows[:, None]
    uv = u[used]
    s_b = u[rows].sum(axis=1)  # empty cells are zero rays: they add nothing
    scatter = uv.T @ uv - (s_b / n_b[rows, None]).T @ s_b
    _, vecs = np.linalg.eigh(scatter)
    a = vecs[:, 0]
    if a @ np.array([0.0, 0.0, 1.0]) < 0:  # keep an upright spin axis upright (identity stays identity)
        a = -a
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - (helper @ a) * a
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    cols = np.nonzero(valid)[1]
    uv = u[valid]
    phi = np.arctan2(uv @ e2, uv @ e1)
    columns = u.shape[1]
    step_az = 2.0 * np.pi / columns
    # The ring must turn positively about a; a scan that turns the other way flips a.
    if columns > 1 and len(phi) > 1:
        # Mean turn between consecutive filled cells (row-major: along each beam).
        slope = np.angle(np.sum(np.exp(1j * np.diff(phi))))
        if slope < 0:
            a, e2 = -a, -e2
            phi = -phi
    phi0 = np.angle(np.mean(np.exp(1j * (phi - step_az * cols))))
    x = np.cos(phi0) * e1 + np.sin(phi0) * e2
    y = np.cross(a, x)
    rot = np.column_stack([x, y, a])
    # An upright sensor stays exactly upright: no rotation to carry.
    return np.eye(3) if np.abs(rot - np.eye(3)).max() < 1e-9 else rot


def _row_angle(angle: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Each beam's elevation: the mean over its filled cells (0 for an empty beam)."""
    count = valid.sum(axis=1)
    total = np.where(valid, angle, 0.0).sum(axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def _column_azimuths(az_cell: np.ndarray, valid: np.ndarray) -> np.ndarray | int:
    """Per-column azimuth from the points (circular mean); a uniform ring becomes an int."""
    c, s = np.where(valid, np.cos(az_cell), 0.0).sum(0), np.where(valid, np.sin(az_cell), 0.0).sum(0)
    az = np.arctan2(s, c)
    filled = valid.any(axis=0)
    columns = az.shape[0]
    uniform = 2.0 * math.pi * np.arange(columns) / columns
    if filled.any():
        wrapped = np.angle(np.exp(1j * (az[filled] - uniform[filled])))
        if np.abs(wrapped).max() < 1e-6:
            return columns
    # Empty columns get the angle they would have on an evenly spaced ring.
    return np.where(filled, az, uniform)


# ---------------------------------------------------------------- decode


def peek_header(
    payload: bytes, *, max_points: int = DEFAULT_MAX_POINTS, max_bytes: int = DEFAULT_MAX_BYTES
) -> Header:
    """Parse and check the header (and range-image dimensions) without touching the body."""
    total = _checked_length(payload, max_bytes)
    magic, version, enc_id, flags, n, step, plen, blen = _HEADER.unpack_from(payload, 0)
    encoding = _checked_fixed_fields(magic, version, enc_id, flags, n, plen, blen, total, max_points)
    if encoding != "raw-f32":
        _check_step_decoded(step)
    time_step, time_bytes, off = _time_descriptor(payload, flags, plen, blen)
    own = plen - (off - HEADER_BYTES)  # the encoding's own parameters
    beams = columns = 0
    if encoding == "range-image":
        beams, columns = _range_image_dims(payload, off, own, flags, n)
    elif encoding == "sensor-range":
        sid, beams, columns, rbytes, fbytes = _sensor_range_params(
            payload, off, own, flags, n, blen, time_bytes
        )
        return Header(
            encoding, version, flags, n, step, plen, blen, total, beams, columns, time_step, time_bytes,
            sid, rbytes, fbytes,
        )  # fmt: skip
    elif own != 0:
        raise CodecError(f"{encoding} takes no parameters, got {own} bytes")
    return Header(encoding, version, flags, n, step, plen, blen, total, beams, columns, time_step, time_bytes)


def _checked_length(payload: bytes, max_bytes: int) -> int:
    """The payload's length: bytes-like, within ``max_bytes``, holding at least a header."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise CodecError(f"payload must be bytes, got {type(payload).__name__}")
    total = len(payload)
    if total > max_bytes:
        raise CodecError(f"payload of {total} bytes exceeds the limit of {max_bytes}")
    if total < HEADER_BYTES:
        raise CodecError(f"payload of {total} bytes is shorter than the {HEADER_BYTES}-byte header")
    return total


def _checked_fixed_fields(
    magic: bytes,
    version: int,
    enc_id: int,
    flags: int,
    n: int,
    plen: int,
    blen: int,
    total: int,
    max_points: int,
) -> str:
    """The fixed header's fields checked against this decoder and the payload -> the encoding."""
    if magic != MAGIC:
        raise CodecError(f"bad magic {bytes(magic)!r}; not a SOAR scan payload")
    if version != VERSION:
        raise CodecError(f"unsupported codec version {version}; this decoder reads version {VERSION}")
    if enc_id >= len(ENCODINGS):
        raise CodecError(f"unknown encoding id {enc_id}")
    if flags & ~_KNOWN_FLAGS:
        raise CodecError(f"unknown flags 0x{flags:04x}")
    if HEADER_BYTES + plen + blen != total:
        raise CodecError(f"payload is {total} bytes but the header declares {HEADER_BYTES} + {plen} + {blen}")
    if n > max_points:
        raise CodecError(f"scan declares {n} points, more than the limit of {max_points}")
    encoding = ENCODINGS[enc_id]
    if encoding != "sensor-range" and flags & (FLAG_INTRINSICS | FLAG_COLUMN_TIMES | FLAG_REFLECTIVITY):
        raise CodecError(f"flags 0x{flags:04x} are for sensor-range payloads only")
    return encoding


def _time_descriptor(payload: bytes, flags: int, plen: int, blen: int) -> tuple[float, int, int]:
    """(time step, time channel bytes, where the encoding's parameters start); (0, 0, header)
    without a time channel."""
    if not flags & FLAG_TIMES:
        return 0.0, 0, HEADER_BYTES
    if plen < _TIMES.size:
        raise CodecError("time channel descriptor is truncated")
    time_step, time_bytes = _TIMES.unpack_from(payload, HEADER_BYTES)
    if not math.isfinite(time_step) or time_step <= 0.0:
        raise CodecError(f"time step {time_step} is not a positive finite number")
    if time_bytes > blen:
        raise CodecError(f"time channel of {time_bytes} bytes is longer than the {blen}-byte body")
    return time_step, time_bytes, HEADER_BYTES + _TIMES.size


def _range_image_dims(payload: bytes, off: int, own: int, flags: int, n: int) -> tuple[int, int]:
    """A range image's (beams, columns), checked against its parameters' length and ``n``."""
    if own < _RI_DIMS.size:
        raise CodecError("range-image parameters are truncated")
    beams, columns = _RI_DIMS.unpack_from(payload, off)
    az_len = _RI_UNIFORM.size if flags & FLAG_UNIFORM_AZIMUTH else 4 * columns
    az_len += _RI_ROTATION.size if flags & FLAG_ROTATED else 0
    if beams == 0 or columns == 0:
        raise CodecError(f"range image of {beams} x {columns} cells is empty")
    if own != _RI_DIMS.size + 4 * beams + az_len:
        raise CodecError(f"range-image parameters are {own} bytes, {beams} x {columns} needs more")
    if n > beams * columns:
        raise CodecError(f"{n} points do not fit a {beams} x {columns} range image")
    return beams, columns


def _sensor_range_params(
    payload: bytes, off: int, own: int, flags: int, n: int, blen: int, time_bytes: int
) -> tuple[int, int, int, int, int]:
    """A sensor range image's (sensor id, beams, columns, range bytes, reflectivity bytes),
    checked against its parameters' length (the intrinsics block when flagged) and the body."""
    if own < _SR_PARAMS.size:
        raise CodecError("sensor-range parameters are truncated")
    sid, beams, columns, rbytes, fbytes = _SR_PARAMS.unpack_from(payload, off)
    block = sensor_image.block_bytes(beams) if flags & FLAG_INTRINSICS else 0
    if beams == 0 or columns == 0:
        raise CodecError(f"range image of {beams} x {columns} cells is empty")
    if own != _SR_PARAMS.size + block:
        raise CodecError(f"sensor-range parameters are {own} bytes, expected {_SR_PARAMS.size + block}")
    if rbytes + fbytes + time_bytes != blen:
        raise CodecError(
            f"sensor-range channels declare {rbytes + fbytes + time_bytes} bytes, body is {blen}"
        )
    if bool(fbytes) != bool(flags & FLAG_REFLECTIVITY):
        raise CodecError("sensor-range reflectivity flag and length disagree")
    if n > beams * columns:
        raise CodecError(f"{n} points do not fit a {beams} x {columns} range image")
    return sid, beams, columns, rbytes, fbytes


def _check_step_decoded(step: float) -> None:
    if not math.isfinite(step) or step <= 0.0:
        raise CodecError(f"header step {step} is not a positive finite number")


def decode(
    payload: bytes,
    *,
    max_points: int = DEFAULT_MAX_POINTS,
    max_bytes: int = DEFAULT_MAX_BYTES,
    max_cells: int = DEFAULT_MAX_CELLS,
) -> np.ndarray:
    """Payload -> (N, 3) float32 points; ``CodecError`` on anything malformed or over a limit."""
    return decode_scan(payload, max_points=max_points, max_bytes=max_bytes, max_cells=max_cells).points


def decode_scan(
    payload: bytes,
    *,
    content_type: str | None = None,
    max_points: int = DEFAULT_MAX_POINTS,
    max_bytes: int = DEFAULT_MAX_BYTES,
    max_cells: int = DEFAULT_MAX_CELLS,
    sensors: SensorCache | None = None,
) -> DecodedScan:
    """A scan payload of any content type the wire accepts -> points and per-point times.

    ``content_type`` is ``application/x-soar-scan`` (the default: this module's payloads) or
    ``application/x-ros-pointcloud2+zstd`` (``soar_client.pointcloud2``; ``max_points``
    bounds its declared height x width). The one function a server calls, whatever the
    transport (gRPC ``Scan.content_type``, REST ``Content-Type``); ``CodecError`` on anything
    malformed or over a limit. A sensor range image's intrinsics are looked up in (or, when
    it carries them, added to) ``sensors``, the process's ``SENSORS`` by default; an id not
    held raises ``UnknownSensorError`` (a ``CodecError``) asking for them again."""
    ctype = (content_type or SCAN_CONTENT_TYPE).split(";")[0].strip().lower()
    if ctype in ROS_CONTENT_TYPES:
        from soar_client import pointcloud2

        return pointcloud2.decode(payload, max_points=max_points, max_bytes=max_bytes)
    if ctype != SCAN_CONTENT_TYPE:
        accepted = ", ".join((SCAN_CONTENT_TYPE, *ROS_CONTENT_TYPES))
        raise CodecError(f"unknown scan content type {ctype!r}; expected one of {accepted}")
    h = peek_header(payload, max_points=max_points, max_bytes=max_bytes)
    if h.encoding == "sensor-range":
        if h.beams * h.columns > max_cells:
            raise CodecError(f"range image of {h.beams} x {h.columns} cells exceeds the limit of {max_cells}")
        return _decode_sensor_range(payload, h, SENSORS if sensors is None else sensors)
    body = bytes(payload[h.point_body])
    point_bytes = h.body_bytes - h.time_bytes
    if h.encoding == "raw-f32":
        if point_bytes != 12 * h.num_points:
            raise CodecError(
                f"raw-f32 body is {point_bytes} bytes, {h.num_points} points need {12 * h.num_points}"
            )
        pts = np.frombuffer(body, dtype="<f4").reshape(h.num_points, 3).astype(np.float32)
    elif h.encoding == "zstd-q":
        raw = _decompress(body, 12 * h.num_points)
        zz = _unshuffle(raw, np.dtype(np.uint32), 3 * h.num_points).reshape(3, h.num_points)
        q = _unzigzag(zz).astype(np.int64)
        for _ in range(2 if h.flags & FLAG_SECOND_ORDER else 1):
            q = np.cumsum(q, axis=1)
        q = (q + 2**31) % 2**32 - 2**31
        pts = (q.T.astype(np.float64) * h.step).astype(np.float32)
    else:
        if h.beams * h.columns > max_cells:
            raise CodecError(f"range image of {h.beams} x {h.columns} cells exceeds the limit of {max_cells}")
        grid, valid = _range_image(payload, h)
        pts = grid[valid].astype(np.float32)
        if pts.shape[0] != h.num_points:
            raise CodecError(f"range image holds {pts.shape[0]} points, the header declares {h.num_points}")
    # A raw NaN or inf point decodes as sent: the map's Scan stage drops and counts it.
    times = None
    if h.has_times:
        times = decode_times(bytes(payload[h.point_body.stop :]), h.num_points, h.time_step)
    return DecodedScan(pts, times)


def _range_cells(payload: bytes, h: Header) -> np.ndarray:
    return range_cells(
        bytes(payload[h.point_body]), h.beams, h.columns, h.num_points, bool(h.flags & FLAG_WIDE)
    )


def range_cells(body: bytes, beams: int, columns: int, count: int, wide: bool) -> np.ndarray:
    """A ``range_body`` -> (beams, columns) quantized ranges, 0 in empty cells; the bitmap
    must match the declared count."""
    dtype = np.uint32 if wide else np.uint16
    itemsize = np.dtype(dtype).itemsize
    size = beams * columns
    nbitmap = (size + 7) // 8
    raw = _decompress(body, nbitmap + count * itemsize)
    filled = np.unpackbits(np.frombuffer(raw, np.uint8, nbitmap), count=size).astype(bool)
    if int(filled.sum()) != count:
        raise CodecError(f"range image marks {int(filled.sum())} cells filled, the header declares {count}")
    resid = _unzigzag_cells(_unshuffle(raw[nbitmap:], np.dtype(dtype), count), dtype)
    mask = (1 << (8 * itemsize)) - 1
    values = np.cumsum(np.cumsum(resid) & mask) & mask
    if count and values.min() == 0:
        raise CodecError("range image has a filled cell at range 0")
    cells = np.zeros(size, np.int64)
    cells[filled] = values
    return cells.reshape(beams, columns)


def _range_angles(payload: bytes, h: Header) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The elevations, azimuths and rotation a range-image payload carries, checked."""
    off = h.param_offset + _RI_DIMS.size
    rot = None
    if h.flags & FLAG_ROTATED:
        rot = np.array(_RI_ROTATION.unpack_from(payload, off)).reshape(3, 3)
        off += _RI_ROTATION.size
        if not np.isfinite(rot).all() or np.abs(rot @ rot.T - np.eye(3)).max() > 1e-6:
            raise CodecError("range-image rotation is not a finite rotation matrix")
    el = np.frombuffer(payload, "<f4", h.beams, off).astype(np.float64)
    off += 4 * h.beams
    if h.flags & FLAG_UNIFORM_AZIMUTH:
        az0, daz = _RI_UNIFORM.unpack_from(payload, off)
        if not (math.isfinite(az0) and math.isfinite(daz)):
            raise CodecError("range-image azimuths are not finite")
        az = az0 + daz * np.arange(h.columns)
    else:
        az = np.frombuffer(payload, "<f4", h.columns, off).astype(np.float64)
    if not (np.isfinite(el).all() and np.isfinite(az).all()):
        raise CodecError("range-image angles are not finite")
    return el, az, rot


def _ray_points(r: np.ndarray, el: np.ndarray, az: np.ndarray, rot: np.ndarray | None) -> np.ndarray:
    """(B, C) ranges on the beams' and columns' rays -> (B, C, 3) points in the sensor frame."""
    ce = np.cos(el)[:, None]
    grid = np.stack(
        [r * ce * np.cos(az)[None, :], r * ce * np.sin(az)[None, :], r * np.sin(el)[:, None]], axis=2
    )
    return grid @ rot.T if rot is not None else grid


def _range_image(payload: bytes, h: Header) -> tuple[np.ndarray, np.ndarray]:
    """Payload -> (beams, columns, 3) float64 points (zeros in empty cells) and the valid mask."""
    el, az, rot = _range_angles(payload, h)
    cells = _range_cells(payload, h)
    return _ray_points(cells.astype(np.float64) * h.step, el, az, rot), cells > 0


# ---------------------------------------------------------------- sensor range images


def encode_sensor_range(
    ranges: np.ndarray,
    intrinsics: SensorIntrinsics,
    *,
    step: float = DEFAULT_SENSOR_STEP,
    level: int = 3,
    send_intrinsics: bool = True,
    reflectivity: np.ndarray | None = None,
    times: np.ndarray | None = None,
    column_times: np.ndarray | None = None,
    time_step: float = DEFAULT_TIME_STEP,
) -> bytes:
    """A real sensor's organized scan -> a ``sensor-range`` payload.

    ``ranges`` (beams, columns) in metres, destaggered as ``intrinsics.pixel_shift`` says (0
    or NaN: no return); the server rebuilds each point within ``step / 2`` along its ray.
    ``send_intrinsics`` carries the intrinsics block (about 3.4 kB for 128 beams); without
    it the payload names only the sensor id, which the server must already hold.
    ``reflectivity`` (beams, columns) uint8 rides along; times are ``times`` per cell or
    ``column_times`` per firing column (an Ouster's per-column timestamps, far smaller)."""
    step = _check_step(step)
    r = np.asarray(ranges, dtype=np.float64)
    shape = (intrinsics.beams, intrinsics.columns)
    if r.shape != shape:
        raise CodecError(f"ranges of shape {r.shape} do not fit the sensor's {shape[0]} x {shape[1]} image")
    empty = ~np.isfinite(r) | (r <= 0.0)
    q = _quantize(np.where(empty, 0.0, r), step, 0, 2**32 - 1, "ranges")
    q[(~empty) & (q == 0)] = 1  # a real range that rounds to 0 would read as empty
    n = int((~empty).sum())
    flags = FLAG_INTRINSICS if send_intrinsics else 0
    body = range_coder.encode_ranges(q, empty, level)
    refl = b""
    if reflectivity is not None:
        f = np.asarray(reflectivity)
        if f.shape != shape or f.dtype.kind not in "ui" or f.min(initial=0) < 0 or f.max(initial=0) > 255:
            raise CodecError(f"reflectivity must be {shape} integers in [0, 255]")
        v = f[~empty].astype(np.uint8)
        refl = _compress(np.diff(v, prepend=np.uint8(0)).tobytes(), level)  # mod 256 deltas
        flags |= FLAG_REFLECTIVITY
    channel = None
    if times is not None and column_times is not None:
        raise CodecError("give times (per cell) or column_times (per firing column), not both")
    if column_times is not None:
        channel = encode_times(check_times(column_times, intrinsics.columns), time_step, level)
        flags |= FLAG_COLUMN_TIMES
    elif times is not None:
        channel = encode_times(check_times(cell_values(times, empty, "times"), n), time_step, level)
    params = _SR_PARAMS.pack(intrinsics.sensor_id, shape[0], shape[1], len(body), len(refl))
    if send_intrinsics:
        params += intrinsics.block
    return _pack("sensor-range", flags, n, step, params, body + refl, channel)


def _decode_sensor_range(payload: bytes, h: Header, sensors: SensorCache) -> DecodedScan:
    off = h.param_offset + _SR_PARAMS.size
    if h.flags & FLAG_INTRINSICS:
        intr = SensorIntrinsics.from_block(bytes(payload[off : off + sensor_image.block_bytes(h.beams)]))
        if intr.sensor_id != h.sensor_id:
            raise CodecError(
                f"the intrinsics carried hash to {sensor_image.sensor_id_hex(intr.sensor_id)}, "
                f"not to the sensor id {sensor_image.sensor_id_hex(h.sensor_id)} they come with"
            )
    else:
        intr = sensors.get(h.sensor_id)
    if (intr.beams, intr.columns) != (h.beams, h.columns):
        raise CodecError(
            f"sensor {sensor_image.sensor_id_hex(h.sensor_id)} is {intr.beams} x {intr.columns}, "
            f"the payload declares {h.beams} x {h.columns}"
        )
    start = HEADER_BYTES + h.param_bytes
    q = range_coder.decode_ranges(
        bytes(payload[start : start + h.range_bytes]), h.beams, h.columns, h.num_points
    )
    cells = np.flatnonzero(q)
    pts = intr.points(q.reshape(-1)[cells] * h.step, cells).astype(np.float32)
    if not np.isfinite(pts).all():
        raise CodecError("decoded points contain NaN or inf")
    refl = None
    if h.flags & FLAG_REFLECTIVITY:
        fstart = start + h.range_bytes
        deltas = np.frombuffer(
            _decompress(bytes(payload[fstart : fstart + h.reflectivity_bytes]), h.num_points), np.uint8
        )
        refl = np.cumsum(deltas, dtype=np.uint8)
    times = None
    if h.has_times:
        tbody = bytes(payload[h.total_bytes - h.time_bytes :])
        if h.flags & FLAG_COLUMN_TIMES:
            per_column = decode_times(tbody, h.columns, h.time_step)
            times = per_column[intr.measurement_columns().reshape(-1)[cells]]
        else:
            times = decode_times(tbody, h.num_points, h.time_step)
    if h.flags & FLAG_INTRINSICS:
        sensors.put(intr)  # only once the whole payload decoded: no junk in the cache
    return DecodedScan(pts, times, refl)


class SensorEncoder:
    """A client's encoder for one sensor: the first payload carries the intrinsics, later
    ones only the sensor id. After the server answers ``unknown sensor id`` (restarted, or
    its cache moved on), ``forget()`` and send again: the next payload carries them."""

    def __init__(self, intrinsics: SensorIntrinsics, *, step: float = DEFAULT_SENSOR_STEP, level: int = 3):
        self.intrinsics = intrinsics
        self.step = _check_step(step)
        self.level = level
        self._sent = False

    @property
    def sensor_id(self) -> int:
        return self.intrinsics.sensor_id

    def forget(self) -> None:
        self._sent = False

    def encode(
        self,
        ranges: np.ndarray,
        *,
        reflectivity: np.ndarray | None = None,
        times: np.ndarray | None = None,
        column_times: np.ndarray | None = None,
        time_step: float = DEFAULT_TIME_STEP,
    ) -> bytes:
        payload = encode_sensor_range(
            ranges,
            self.intrinsics,
            step=self.step,
            level=self.level,
            send_intrinsics=not self._sent,
            reflectivity=reflectivity,
            times=times,
            column_times=column_times,
            time_step=time_step,
        )
        self._sent = True
        return payload


def is_unknown_sensor(message: str) -> bool:
    """Whether a server's error message is the one asking for the intrinsics again."""
    return "unknown sensor id" in message
