"""Query preparation: send only what the map can use, in the fewest bytes the link needs.

The server voxelizes every scan at the map's voxel size and ignores returns outside the
sensor's useful range, so cropping and voxel-averaging on the drone loses nothing the map
would use, and shrinks the query many times before the codec even starts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import soar_client.codec as codec
from soar_client.codec import CodecError, SensorEncoder
from soar_client.results import MapInfo
from soar_client.voxels import voxel_index

# Links slower than this get the most compact encoding at a higher zstd level: the extra
# encode milliseconds are far fewer than the milliseconds the saved bytes take to send.
SLOW_LINK_KBPS = 2_000.0
# Links faster than this (loopback, a wired LAN) take raw float32: nothing to gain.
FAST_LINK_KBPS = 1_000_000.0
# The encoding that lets preparation choose (the same as giving none).
AUTO = "auto"


@dataclass(frozen=True)
class Prepared:
    """An encoded query ready to send."""

    payload: bytes
    encoding: str
    num_points: int
    # sensor-range: whether the payload carries the sensor's intrinsics, not just its id.
    with_intrinsics: bool = False


def range_mask(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """Which points lie at a distance from the sensor in [min_range, max_range] (0: no bound)."""
    keep = np.ones(len(points), dtype=bool)
    if min_range <= 0.0 and max_range <= 0.0:
        return keep
    r2 = np.einsum("ij,ij->i", points, points, dtype=np.float64)
    if min_range > 0.0:
        keep &= r2 >= min_range * min_range
    if max_range > 0.0:
        keep &= r2 <= max_range * max_range
    return keep


def crop_range(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """Keep points whose distance from the sensor lies in [min_range, max_range] (0: no bound)."""
    if min_range <= 0.0 and max_range <= 0.0:
        return points
    return points[range_mask(points, min_range, max_range)]


def voxel_mean(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel of side ``voxel``: the mean of its members (float32)."""
    return voxel_mean_times(points, None, voxel)[0]


def voxel_mean_times(
    points: np.ndarray, times: np.ndarray | None, voxel: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """``voxel_mean``, and each voxel's mean time (its members are neighbours in space,
    fired within a few microseconds, except where a voxel straddles the sweep's seam)."""
    if voxel <= 0.0 or len(points) == 0:
        return points.astype(np.float32, copy=False), times
    try:  # the one voxel grouping the server's steps use too
        first, inverse, counts = voxel_index(points, voxel)
    except ValueError as exc:
        raise CodecError(str(exc)) from exc
    out = np.empty((len(counts), 3), dtype=np.float64)
    for axis in range(3):
        out[:, axis] = np.bincount(inverse, weights=points[:, axis], minlength=len(counts))
    # Voxels in the order of their first point: a scan in sensor order stays in sensor order,
    # which the codec compresses better than any sort.
    order = np.argsort(first, kind="stable")
    mean_t = None
    if times is not None:
        mean_t = (np.bincount(inverse, weights=times, minlength=len(counts)) / counts)[order]
    return (out[order] / counts[order, None]).astype(np.float32), mean_t


def _organized_crop(grid: np.ndarray, info: MapInfo | None) -> np.ndarray:
    """Empty the cells of an organized scan outside the useful range (its shape stays)."""
    g = np.array(grid, dtype=np.float32)
    g[_no_use(np.linalg.norm(g, axis=2), info)] = 0.0
    return g


def _no_use(r: np.ndarray, info: MapInfo | None) -> np.ndarray:
    """Which ranges the map cannot use: no return (not finite), or outside its range."""
    bad = ~np.isfinite(r)
    if info is not None and info.min_range_m > 0:
        bad |= r < info.min_range_m
    if info is not None and info.max_range_m > 0:
        bad |= r > info.max_range_m
    return bad


def _flat_times(points: np.ndarray, times: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """``flat_points`` and the times that go with the points it keeps."""
    if times is None:
        return flat_points(points), None
    pts = np.asarray(points)
    t = np.asarray(times, dtype=np.float64)
    if pts.ndim == 3 and pts.shape[2] == 3:
        if t.size != pts.shape[0] * pts.shape[1]:
            raise CodecError(f"times must be one per cell {pts.shape[:2]}, got shape {t.shape}")
        flat = pts.reshape(-1, 3)
        keep = np.isfinite(flat).all(axis=1) & (np.abs(flat).sum(axis=1) > 0)
        return flat_points(pts), t.reshape(-1)[keep]
    flat = flat_points(pts)
    if t.shape != (len(flat),):
        raise CodecError(f"times must be one per point ({len(flat)}), got shape {t.shape}")
    return flat, t


def flat_points(points: np.ndarray) -> np.ndarray:
    """(N, 3) finite points from an (N, 3) or organized (B, C, 3) array (empty cells dropped)."""
    pts = np.asarray(points)
    if pts.ndim == 3 and pts.shape[2] == 3:
        pts = pts.reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1) & (np.abs(pts).sum(axis=1) > 0)]
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CodecError(f"points must have shape (N, 3) or (beams, columns, 3), got {pts.shape}")
    return pts.astype(np.float32, copy=False)


def prepare_query(
    points: np.ndarray,
    info: MapInfo | None,
    *,
    encoding: str | None = None,
    bandwidth_kbps: float | None = None,
    prepare: bool = True,
    step: float = 0.01,
    sensor: SensorEncoder | None = None,
    ranges: np.ndarray | None = None,
    times: np.ndarray | None = None,
) -> Prepared:
    """Crop, voxel-downsample and encode a scan for ``info``'s map.

    ``encoding`` forces one (``"auto"`` or None lets it choose); otherwise, for an
    organized scan of a ``sensor`` whose intrinsics the client knows, ``sensor-range`` (the
    range channel alone, the intrinsics sent once; ``ranges`` (beams, columns) in metres if
    the caller has them, else measured from the points); for other scans the smallest of
    zstd-q and (organized) range-image. The bandwidth hint raises the zstd level on a slow
    link and sends raw float32 on a link so fast that encoding would cost more than it saves.

    ``times`` (seconds within the sweep, for deskewing) ride along: one per point (N,), per
    cell of an organized scan (B, C), or for a known sensor one per firing column (C,);
    a voxel mean carries its members' mean time."""
    arr = np.asarray(points)
    organized = arr.ndim == 3 and arr.shape[2] == 3 and arr.shape[0] > 1
    encoding = _checked_encoding(encoding, organized, sensor)
    fast = bandwidth_kbps is not None and bandwidth_kbps >= FAST_LINK_KBPS
    if sensor is not None and organized and (encoding == "sensor-range" or (encoding is None and not fast)):
        return _sensor_query(arr, ranges, info if prepare else None, sensor, times)
    flat, t = _cloud(arr, times, info, prepare)
    slow = bandwidth_kbps is not None and bandwidth_kbps < SLOW_LINK_KBPS
    level = 15 if slow else 3  # measured: level 15 is ~3 % smaller than 3 on os1-128 scans, +20 ms
    if encoding is None and fast:
        encoding = "raw-f32"
    if encoding == "raw-f32" or encoding == "zstd-q":
        return Prepared(codec.encode(flat, encoding, step=step, level=level, times=t), encoding, len(flat))
    candidates = [] if encoding == "range-image" else [("zstd-q", flat, t)]
    if organized and (encoding == "range-image" or encoding is None):
        cell_t = None if times is None else np.asarray(times, np.float64).reshape(arr.shape[:2])
        candidates.append(("range-image", _organized_crop(arr, info if prepare else None), cell_t))
    return _smallest(candidates, encoding, step, level)


def _checked_encoding(encoding: str | None, organized: bool, sensor: SensorEncoder | None) -> str | None:
    """The encoding asked for, None for the automatic choice; one the scan cannot take is refused."""
    encoding = None if encoding == AUTO else encoding
    if encoding is not None and encoding not in codec.ENCODINGS:
        raise CodecError(f"unknown encoding {encoding!r}; expected one of {', '.join(codec.ENCODINGS)}")
    if encoding == "range-image" and not organized:
        raise CodecError("range-image needs an organized (beams, columns, 3) scan")
    if encoding == "sensor-range" and (sensor is None or not organized):
        raise CodecError(
            "sensor-range needs an organized (beams, columns, 3) scan and the sensor's intrinsics"
        )
    return encoding


def _cloud(
    arr: np.ndarray, times: np.ndarray | None, info: MapInfo | None, prepare: bool
) -> tuple[np.ndarray, np.ndarray | None]:
    """The scan as (N, 3) points with their times: prepared, the finite points in the map's
    range, one mean per voxel of its size."""
    flat, t = _flat_times(arr, times)
    if prepare:
        # No-return rows (NaN, inf) are not points: a prepared query drops them.
        finite = np.isfinite(flat).all(axis=1)
        flat, t = flat[finite], None if t is None else t[finite]
    if prepare and info is not None:
        keep = range_mask(flat, info.min_range_m, info.max_range_m)
        flat, t = voxel_mean_times(flat[keep], None if t is None else t[keep], info.voxel_size_m)
    if not np.isfinite(flat).all():
        raise CodecError("points contain NaN or inf")
    return flat, t


def _smallest(
    candidates: list[tuple[str, np.ndarray, np.ndarray | None]], encoding: str | None, step: float, level: int
) -> Prepared:
    """The smallest payload of the candidate (encoding, data, times); one that cannot encode
    its data is skipped unless it was asked for."""
    best: Prepared | None = None
    for name, data, data_t in candidates:
        try:
            payload = codec.encode(data, name, step=step, level=level, times=data_t)
        except CodecError:
            if encoding == name:
                raise
            continue  # an organized-looking array the range image cannot describe
        n = codec.peek_header(payload, max_points=2**32, max_bytes=len(payload)).num_points
        if best is None or len(payload) < len(best.payload):
            best = Prepared(payload, name, n)
    assert best is not None
    return best


def _sensor_query(
    grid: np.ndarray,
    ranges: np.ndarray | None,
    info: MapInfo | None,
    sensor: SensorEncoder,
    times: np.ndarray | None = None,
) -> Prepared:
    """An organized scan of a known sensor -> its range channel, cropped to the map's range
    (a range image cannot voxel-average; at 2 cm steps it is smaller than any cloud)."""
    intr = sensor.intrinsics
    if ranges is None:
        ranges = intr.ranges_from_points(grid)
    r = np.array(ranges, dtype=np.float64)
    if r.shape != (intr.beams, intr.columns):
        raise CodecError(f"ranges of shape {r.shape} do not fit the sensor's {intr.beams} x {intr.columns}")
    # Crop on the range itself: within the beam origin's few centimetres of the distance
    # crop_range measures for clouds, and no pass over the points.
    r[_no_use(r, info)] = 0.0
    t = None if times is None else np.asarray(times, dtype=np.float64)
    if t is not None and t.shape == (intr.columns,):
        payload = sensor.encode(r, column_times=t)  # one time per firing column
    else:
        payload = sensor.encode(r, times=t)
    h = codec.peek_header(payload, max_points=2**32, max_bytes=len(payload))
    return Prepared(payload, "sensor-range", h.num_points, bool(h.flags & codec.FLAG_INTRINSICS))
