"""Per-point time on the wire: every encoding carries it, in its points' order, to the step."""

from __future__ import annotations

import numpy as np
import pytest
from test_client_codec import organized_scan

from soar_client import codec
from soar_client.codec import CodecError, DecodedScan


def _sweep(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 30, (n, 3)).astype(np.float32)
    times = np.sort(rng.uniform(0.0, 0.1, n))  # a 10 Hz sweep
    return pts, times


def _pairs(points: np.ndarray, times: np.ndarray, step: float) -> np.ndarray:
    """(x, y, z, t) rows in a canonical order, points quantized: the set a payload must keep."""
    q = np.rint(points.astype(np.float64) / step)
    rows = np.column_stack([q, times])
    return rows[np.lexsort(rows.T[::-1])]


def test_raw_f32_carries_times_to_the_microsecond() -> None:
    pts, t = _sweep(800)
    scan = codec.decode_scan(codec.encode(pts, "raw-f32", times=t))
    assert isinstance(scan, DecodedScan)
    np.testing.assert_array_equal(scan.points, pts)
    assert scan.times is not None and scan.times.dtype == np.float32 and scan.times.shape == (800,)
    assert np.abs(scan.times - t).max() <= 0.5e-6 + 1e-8


@pytest.mark.parametrize("seed", range(3))
def test_zstd_q_times_follow_their_points_through_the_reorder(seed: int) -> None:
    pts, t = _sweep(2000, seed)
    perm = np.random.default_rng(seed + 10).permutation(len(pts))  # a shuffled cloud gets sorted
    pts, t = pts[perm], t[perm]
    payload = codec.encode(pts, "zstd-q", times=t, time_step=1e-6)
    scan = codec.decode_scan(payload)
    assert scan.times is not None
    # Each decoded point still has its own time: match the two sets of (point, time) rows.
    want = _pairs(pts, np.rint(t / 1e-6) * 1e-6, 0.01)
    got = _pairs(scan.points, scan.times.astype(np.float64), 0.01)
    np.testing.assert_array_equal(got[:, :3], want[:, :3])
    assert np.abs(got[:, 3] - want[:, 3]).max() <= 1e-7


def test_time_step_is_stated_and_honoured() -> None:
    pts, t = _sweep(500)
    payload = codec.encode(pts, "zstd-q", times=t, time_step=1e-4)
    h = codec.peek_header(payload)
    assert h.has_times and h.time_step == pytest.approx(1e-4)
    scan = codec.decode_scan(payload)
    assert scan.times is not None
    back = _pairs(scan.points, scan.times.astype(np.float64), 0.01)
    want = _pairs(pts, t, 0.01)
    assert np.abs(back[:, 3] - want[:, 3]).max() <= 0.5e-4 + 1e-7


def test_range_image_times_per_cell_in_row_major_order() -> None:
    grid, r = organized_scan()
    valid = r > 0
    beams, columns = r.shape
    cell_t = np.broadcast_to(np.arange(columns) * (0.1 / columns), (beams, columns))
    scan = codec.decode_scan(codec.encode(grid, "range-image", times=cell_t))
    assert scan.times is not None
    assert np.abs(scan.times - cell_t[valid]).max() <= 0.5e-6 + 1e-8
    # A steady firing rate costs little: second differences are mostly zero (the rounding
    # of 390.625 us to whole microseconds and the empty cells leave the rest).
    with_t = len(codec.encode(grid, "range-image", times=cell_t))
    assert with_t - len(codec.encode(grid, "range-image")) < 0.5 * valid.sum()


def test_no_times_means_none_and_decode_still_returns_points() -> None:
    pts, _ = _sweep(100)
    payload = codec.encode(pts, "zstd-q")
    assert codec.decode_scan(payload).times is None
    assert codec.decode(codec.encode(pts, "zstd-q", times=np.zeros(100))).shape == (100, 3)


@pytest.mark.parametrize(
    "times, message",
    [
        (np.zeros(99), "one value per point"),
        (np.full(100, np.nan), "NaN"),
        (np.full(100, 1e4), "do not fit"),
        (np.array(["a"] * 100), "numeric"),
    ],
)
def test_bad_times_are_refused_when_encoding(times: np.ndarray, message: str) -> None:
    pts, _ = _sweep(100)
    with pytest.raises(CodecError, match=message):
        codec.encode(pts, "zstd-q", times=times)


def test_time_channel_lies_are_refused_when_decoding() -> None:
    pts, t = _sweep(300)
    good = codec.encode(pts, "zstd-q", times=t)
    h = codec.peek_header(good)
    import struct

    # The descriptor says the time body is longer than the whole body.
    bad = bytearray(good)
    struct.pack_into("<dI", bad, codec.HEADER_BYTES, 1e-6, h.body_bytes + 1)
    with pytest.raises(CodecError, match="longer than"):
        codec.decode_scan(bytes(bad))
    # A zero time step.
    struct.pack_into("<dI", bad, codec.HEADER_BYTES, 0.0, h.time_bytes)
    with pytest.raises(CodecError, match="time step"):
        codec.decode_scan(bytes(bad))
    # A time body cut short: the points' body takes bytes the time body needed.
    struct.pack_into("<dI", bad, codec.HEADER_BYTES, 1e-6, h.time_bytes - 3)
    with pytest.raises(CodecError):
        codec.decode_scan(bytes(bad))
    # The flag without a descriptor.
    plain = bytearray(codec.encode(pts, "raw-f32"))
    struct.pack_into("<H", plain, 6, codec.FLAG_TIMES)
    with pytest.raises(CodecError, match="truncated"):
        codec.decode_scan(bytes(plain))


def test_unknown_content_type_is_refused() -> None:
    pts, _ = _sweep(10)
    with pytest.raises(CodecError, match="content type"):
        codec.decode_scan(codec.encode(pts), content_type="image/png")
    scan = codec.decode_scan(codec.encode(pts), content_type="application/x-soar-scan; v=1")
    assert scan.points.shape == (10, 3)


def test_prepared_queries_carry_times_voxel_means_their_mean() -> None:
    from soar_client.prepare import prepare_query
    from soar_client.results import MapInfo

    info = MapInfo("m", "v1", ("v1",), True, True, 0.5, 1.0, 100.0, "cpu", 0)
    rng = np.random.default_rng(5)
    # Two tight clusters fired at different times of the sweep, plus a point out of range.
    a = np.array([10.0, 0.0, 0.0]) + rng.uniform(0, 0.1, (50, 3))
    b = np.array([0.0, 20.0, 0.0]) + rng.uniform(0, 0.1, (50, 3))
    pts = np.vstack([a, b, [[500.0, 0, 0]]]).astype(np.float32)
    t = np.concatenate([np.full(50, 0.01), np.full(50, 0.09), [0.05]]) + rng.uniform(0, 1e-3, 101)
    q = prepare_query(pts, info, encoding="zstd-q", times=t)
    scan = codec.decode_scan(q.payload)
    assert scan.times is not None and len(scan.points) == len(scan.times) <= 16
    near_a = np.linalg.norm(scan.points - [10, 0, 0], axis=1) < 1.0
    assert near_a.any() and (~near_a).any()
    assert np.abs(scan.times[near_a] - 0.0105).max() < 1e-3
    assert np.abs(scan.times[~near_a] - 0.0905).max() < 1e-3
    with pytest.raises(CodecError, match="one per point"):
        prepare_query(pts, info, times=t[:-1])


def test_prepared_organized_scans_carry_cell_times() -> None:
    from soar_client.prepare import prepare_query

    grid, r = organized_scan()
    cell_t = np.broadcast_to(np.arange(r.shape[1]) * 1e-4, r.shape)
    q = prepare_query(grid, None, encoding="range-image", prepare=False, times=cell_t)
    scan = codec.decode_scan(q.payload)
    assert scan.times is not None and np.abs(scan.times - cell_t[r > 0]).max() <= 1e-6


def test_times_that_do_not_fit_name_their_step_in_seconds() -> None:
    """The quantizer's refusal of per-point times gave their time step in metres."""
    from soar_client.codec import CodecError, encode_times

    with pytest.raises(CodecError, match=r"step 1e-06 s;"):
        encode_times(np.array([0.0, 1e5]), 1e-6, 3)
