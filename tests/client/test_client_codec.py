"""The scan codec: round trips within step/2, and every malformed payload refused cleanly."""

from __future__ import annotations

import struct
import tracemalloc
from collections.abc import Callable

import numpy as np
import pytest
import zstandard

from soar_client import codec
from soar_client.codec import HEADER_BYTES, CodecError


def organized_scan(beams: int = 32, columns: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A spinning sensor 30 m above a ground plane with a wall: (B, C, 3) points and ranges."""
    rng = np.random.default_rng(seed)
    el = np.deg2rad(np.linspace(-40.0, 5.0, beams))
    az = 2 * np.pi * np.arange(columns) / columns
    d = np.stack(
        [
            np.cos(el)[:, None] * np.cos(az)[None],
            np.cos(el)[:, None] * np.sin(az)[None],
            np.sin(el)[:, None] * np.ones(columns),
        ],
        axis=2,
    )
    r = np.zeros((beams, columns))
    down = d[..., 2] < -1e-3
    r[down] = 30.0 / -d[..., 2][down]
    with np.errstate(all="ignore"):
        t = 40.0 / d[..., 0]
    wall = (t > 0) & ((t < r) | (r == 0)) & (np.abs(t * d[..., 1]) < 20)
    r[wall] = t[wall]
    r[r > 120] = 0.0
    r = np.where(r > 0, r + rng.normal(0, 0.02, r.shape), 0.0)
    r[rng.random(r.shape) < 0.1] = 0.0
    pts = (d * r[..., None]).astype(np.float32)
    return pts, r


def _as_set(points: np.ndarray, step: float) -> np.ndarray:
    q = np.rint(points.astype(np.float64) / step).astype(np.int64)
    return q[np.lexsort(q.T[::-1])]


def _header(payload: bytes) -> list:
    return list(struct.unpack_from("<4sBBHIdII", payload, 0))


def _with_header(payload: bytes, **changes: object) -> bytes:
    fields = ["magic", "version", "encoding", "flags", "num_points", "step", "param_bytes", "body_bytes"]
    values = _header(payload)
    for key, value in changes.items():
        values[fields.index(key)] = value
    return struct.pack("<4sBBHIdII", *values) + payload[HEADER_BYTES:]


# ---------------------------------------------------------------- round trips


def test_raw_f32_is_exact() -> None:
    pts = np.random.default_rng(1).normal(0, 50, (500, 3)).astype(np.float32)
    payload = codec.encode(pts, "raw-f32")
    assert len(payload) == HEADER_BYTES + 12 * 500
    np.testing.assert_array_equal(codec.decode(payload), pts)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("step", [0.01, 0.002, 0.05])
def test_zstd_q_round_trip_within_half_a_step(seed: int, step: float) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3000))
    pts = (rng.normal(0, 1, (n, 3)) * rng.uniform(0.1, 150, 3)).astype(np.float32)
    back = codec.decode(codec.encode(pts, "zstd-q", step=step))
    assert back.dtype == np.float32 and back.shape == pts.shape
    # The order is not kept; the set of quantized points is.
    a = _as_set(pts, step)
    b = _as_set(back, step)
    np.testing.assert_array_equal(a, b)
    # Every axis within step/2 of the original (plus float32 rounding of the output).
    q = np.rint(pts.astype(np.float64) / step)
    err = np.abs(q * step - pts.astype(np.float64))
    tol = step / 2 + 1e-6 * np.abs(pts).max()
    assert err.max() <= tol
    assert np.abs(b * step - a * step).max() == 0


def test_zstd_q_far_spread_falls_back_past_the_morton_range() -> None:
    pts = np.array([[0, 0, 0], [30_000.0, -40_000.0, 1.0], [0.5, 0.25, -0.125]], np.float32)
    back = codec.decode(codec.encode(pts, "zstd-q", step=0.01))
    np.testing.assert_array_equal(_as_set(back, 0.01), _as_set(pts, 0.01))


def test_zstd_q_empty_and_single_point() -> None:
    assert codec.decode(codec.encode(np.zeros((0, 3), np.float32))).shape == (0, 3)
    one = np.array([[1.234, -5.678, 9.0]], np.float32)
    np.testing.assert_allclose(codec.decode(codec.encode(one)), one, atol=0.005 + 1e-6)


def test_zstd_q_compresses_a_scan_well_beyond_raw() -> None:
    grid, r = organized_scan(64, 512)
    pts = grid[r > 0]
    assert len(codec.encode(pts, "zstd-q")) * 3.0 < len(codec.encode(pts, "raw-f32"))


def test_range_image_from_organized_points() -> None:
    grid, r = organized_scan()
    valid = r > 0
    payload = codec.encode(grid, "range-image")
    h = codec.peek_header(payload)
    assert (h.encoding, h.beams, h.columns, h.num_points) == ("range-image", 32, 256, int(valid.sum()))
    assert h.flags & codec.FLAG_UNIFORM_AZIMUTH  # the ring is evenly spaced: two numbers, not a table
    back = codec.decode(payload)
    # Row-major order of the filled cells, each axis within step/2 of the original.
    assert np.abs(back - grid[valid]).max() <= 0.005 + 1e-4
    assert len(payload) < len(codec.encode(grid[valid], "zstd-q"))


def test_encode_range_image_with_explicit_angles_and_table() -> None:
    rng = np.random.default_rng(3)
    ranges = rng.uniform(1, 100, (8, 16))
    ranges[rng.random(ranges.shape) < 0.3] = np.nan  # empty cells
    el = np.deg2rad(np.linspace(-15, 15, 8))
    az = np.sort(rng.uniform(-np.pi, np.pi, 16))
    back = codec.decode(codec.encode_range_image(ranges, el, az, 0.01))
    el32, az32 = el.astype(np.float32).astype(np.float64), az.astype(np.float32).astype(np.float64)
    r = np.round(ranges / 0.01) * 0.01
    want = np.stack(
        [
            r * np.cos(el32)[:, None] * np.cos(az32)[None],
            r * np.cos(el32)[:, None] * np.sin(az32)[None],
            r * np.sin(el32)[:, None] * np.ones(16),
        ],
        axis=2,
    )[np.isfinite(ranges)]
    np.testing.assert_allclose(back, want, atol=1e-4)
    assert back.shape[0] == int(np.isfinite(ranges).sum())


def test_range_image_wide_cells_for_long_ranges() -> None:
    ranges = np.full((2, 4), 1000.0)  # 100,000 cm does not fit uint16
    payload = codec.encode_range_image(ranges, np.zeros(2), 4, 0.01)
    assert codec.peek_header(payload).flags & codec.FLAG_WIDE
    np.testing.assert_allclose(np.linalg.norm(codec.decode(payload), axis=1), 1000.0, atol=1e-3)


def test_range_image_refuses_an_unorganized_cloud() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(CodecError, match="fixed beam"):
        codec.encode(rng.normal(0, 10, (8, 16, 3)), "range-image")
    with pytest.raises(CodecError, match="organized"):
        codec.encode(rng.normal(0, 10, (100, 3)), "range-image")


# ---------------------------------------------------------------- bad input to encode


@pytest.mark.parametrize(
    ("points", "encoding", "match"),
    [
        (np.zeros((4, 2)), "zstd-q", "shape"),
        (np.array([[0, 0, np.nan]]), "zstd-q", "NaN"),
        (np.array([[0, 0, np.inf]]), "raw-f32", "NaN"),
        (np.zeros((4, 3)), "lz4", "unknown encoding"),
        (np.array([["a", "b", "c"]]), "zstd-q", "numeric"),
        (np.array([[3e7, 0, 0]], np.float32), "zstd-q", "larger step"),
    ],
)
def test_encode_refuses_bad_input(points: np.ndarray, encoding: str, match: str) -> None:
    with pytest.raises(CodecError, match=match):
        codec.encode(points, encoding)


def test_encode_refuses_bad_step_and_level() -> None:
    pts = np.zeros((3, 3), np.float32)
    for step in (0.0, -1.0, float("nan")):
        with pytest.raises(CodecError, match="step"):
            codec.encode(pts, step=step)
    with pytest.raises(CodecError, match="level"):
        codec.encode(pts, level=99)


# ---------------------------------------------------------------- malformed payloads


@pytest.fixture(params=["raw-f32", "zstd-q", "range-image"])
def payload(request: pytest.FixtureRequest) -> bytes:
    grid, r = organized_scan(8, 32)
    if request.param == "range-image":
        return codec.encode(grid, "range-image")
    return codec.encode(grid[r > 0], request.param)


def test_every_truncation_is_refused(payload: bytes) -> None:
    for cut in range(len(payload)):
        with pytest.raises(CodecError):
            codec.decode(payload[:cut])


def test_trailing_bytes_are_refused(payload: bytes) -> None:
    with pytest.raises(CodecError, match="declares"):
        codec.decode(payload + b"\0")


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"magic": b"SOAP"}, "magic"),
        ({"version": 2}, "version"),
        ({"encoding": 9}, "encoding"),
        ({"flags": 0x8000}, "flags"),
        ({"flags": 0x20}, "flags"),  # a sensor-range flag on another encoding
        ({"step": float("nan")}, "step"),
        ({"step": -0.01}, "step"),
    ],
)
def test_bad_header_fields(payload: bytes, changes: dict, match: str) -> None:
    h = codec.peek_header(payload)
    if "step" in changes and h.encoding == "raw-f32":
        pytest.skip("raw-f32 has no step")
    with pytest.raises(CodecError, match=match):
        codec.decode(_with_header(payload, **changes))


def test_point_count_mismatch(payload: bytes) -> None:
    n = codec.peek_header(payload).num_points
    with pytest.raises(CodecError):
        codec.decode(_with_header(payload, num_points=n - 1))
    with pytest.raises(CodecError):
        codec.decode(_with_header(payload, num_points=n + 1))


def test_length_fields_must_add_up(payload: bytes) -> None:
    h = codec.peek_header(payload)
    with pytest.raises(CodecError, match="declares"):
        codec.decode(_with_header(payload, body_bytes=h.body_bytes + 1))
    with pytest.raises(CodecError):
        codec.decode(_with_header(payload, param_bytes=h.param_bytes + 4, body_bytes=h.body_bytes - 4))


def test_limits_apply_before_decoding(payload: bytes) -> None:
    n = codec.peek_header(payload).num_points
    with pytest.raises(CodecError, match="limit"):
        codec.decode(payload, max_points=n - 1)
    with pytest.raises(CodecError, match="limit"):
        codec.decode(payload, max_bytes=len(payload) - 1)


def test_corrupt_zstd_body() -> None:
    pts = np.random.default_rng(0).normal(0, 10, (2000, 3))
    good = codec.encode(pts, "zstd-q")
    bad = bytearray(good)
    for i in range(HEADER_BYTES + 20, len(bad), 7):
        bad[i] ^= 0x5A
    with pytest.raises(CodecError):
        codec.decode(bytes(bad))
    with pytest.raises(CodecError, match="zstd"):
        head = struct.pack("<4sBBHIdII", b"SOAR", 1, 1, 0, 1, 0.01, 0, 9)
        codec.decode(head + b"not zstd!")


def test_a_raw_nan_point_decodes_as_sent() -> None:
    """The decoder decodes; dropping what no sensor returns is the map's Scan stage's (soar.scan)."""
    pts = np.ones((2, 3), np.float32)
    pts_bytes = bytearray(codec.encode(pts, "raw-f32"))
    pts_bytes[HEADER_BYTES : HEADER_BYTES + 4] = np.array([np.nan], "<f4").tobytes()
    out = codec.decode(bytes(pts_bytes))
    assert np.isnan(out[0, 0]) and np.array_equal(out[1], pts[1])


def _zstd_q_payload(num_points: int, raw: bytes, *, content_size: bool = True) -> bytes:
    body = zstandard.ZstdCompressor(write_content_size=True).compress(raw)
    if not content_size:
        cobj = zstandard.ZstdCompressor(write_content_size=False).compressobj()
        body = cobj.compress(raw) + cobj.flush()
    head = struct.pack("<4sBBHIdII", b"SOAR", 1, 1, 0, num_points, 0.01, 0, len(body))
    return head + body


def _peak_bytes(fn: Callable[[], object]) -> int:
    tracemalloc.start()
    try:
        with pytest.raises(CodecError):
            fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_decompression_bombs_are_refused_without_allocating() -> None:
    huge = bytes(400 * 1024 * 1024 // 4)  # 100 MB of zeros: a few kB compressed
    # 1. The header admits 10 points, the frame would inflate to 100 MB.
    bomb = _zstd_q_payload(10, huge)
    assert len(bomb) < 10_000
    assert _peak_bytes(lambda: codec.decode(bomb)) < 2_000_000
    # 2. The frame hides its size (streamed): refused, never inflated.
    hidden = _zstd_q_payload(10, huge, content_size=False)
    assert _peak_bytes(lambda: codec.decode(hidden)) < 2_000_000
    # 3. The frame lies: its content-size field is patched down to what the header implies.
    frame = bytearray(bomb[HEADER_BYTES:])
    assert frame[4] >> 6 == 2 and not frame[4] & 0x20  # 4-byte size field after the window byte
    frame[6:10] = struct.pack("<I", 120)
    liar_frame = bomb[:HEADER_BYTES] + bytes(frame)
    assert _peak_bytes(lambda: codec.decode(liar_frame)) < 2_000_000
    # 3b. An empty scan whose frame hides a payload.
    hidden_empty = _zstd_q_payload(0, huge, content_size=False)
    assert _peak_bytes(lambda: codec.decode(hidden_empty)) < 2_000_000
    # 4. The header itself declares a billion points.
    liar = _zstd_q_payload(1_000_000_000, b"")
    assert _peak_bytes(lambda: codec.decode(liar)) < 100_000
    # 5. A range image of 65535 x 65535 empty cells.
    ri = struct.pack("<II", 65535, 65535) + bytes(4 * 65535) + struct.pack("<dd", 0.0, 1e-4)
    body = b"\x28\xb5\x2f\xfd"  # a zstd magic and nothing else
    head = struct.pack("<4sBBHIdII", b"SOAR", 1, 2, codec.FLAG_UNIFORM_AZIMUTH, 0, 0.01, len(ri), len(body))
    assert _peak_bytes(lambda: codec.decode(head + ri + body)) < 2_000_000


def test_range_image_dimension_errors() -> None:
    good = codec.encode_range_image(np.ones((4, 8)), np.zeros(4), 8, 0.01)
    h = codec.peek_header(good)
    params = bytearray(good[HEADER_BYTES : HEADER_BYTES + h.param_bytes])
    params[0:8] = struct.pack("<II", 5, 8)  # declares a beam the parameters do not carry
    with pytest.raises(CodecError, match="parameters"):
        codec.decode(good[:HEADER_BYTES] + bytes(params) + good[HEADER_BYTES + h.param_bytes :])
    params[0:8] = struct.pack("<II", 0, 8)
    with pytest.raises(CodecError, match="empty"):
        codec.decode(good[:HEADER_BYTES] + bytes(params) + good[HEADER_BYTES + h.param_bytes :])
    nan_angles = bytearray(good)
    nan_angles[HEADER_BYTES + 8 : HEADER_BYTES + 12] = np.array([np.nan], "<f4").tobytes()
    with pytest.raises(CodecError, match="not finite"):
        codec.decode(bytes(nan_angles))


def test_not_bytes() -> None:
    with pytest.raises(CodecError, match="bytes"):
        codec.decode("SOAR")  # type: ignore[arg-type]


def test_peek_header_does_not_decode() -> None:
    pts = np.random.default_rng(0).normal(0, 10, (100, 3))
    good = codec.encode(pts, "zstd-q")
    garbage_body = good[:HEADER_BYTES] + bytes(len(good) - HEADER_BYTES)
    h = codec.peek_header(garbage_body)
    assert (h.encoding, h.num_points, h.step) == ("zstd-q", 100, 0.01)
    with pytest.raises(CodecError):
        codec.decode(garbage_body)


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.mark.parametrize("seed", range(3))
def test_range_image_measures_a_tilted_mount(seed: int) -> None:
    """A LiDAR mounted with its spin axis along the flight direction (the simulator's mount):
    the codec finds the spin axis and column 0 from the points and carries the rotation."""
    rng = np.random.default_rng(seed)
    grid, r = organized_scan(32, 256, seed)
    rot = _rot(rng.normal(size=3), rng.uniform(0.3, 2.5))
    tilted = (grid.astype(np.float64) @ rot.T).astype(np.float32)
    payload = codec.encode(tilted, "range-image")
    h = codec.peek_header(payload)
    assert h.flags & codec.FLAG_ROTATED and h.flags & codec.FLAG_UNIFORM_AZIMUTH
    back = codec.decode(payload)
    assert np.abs(back - tilted[r > 0]).max() <= 0.005 + 1e-4


def test_range_image_refuses_a_broken_rotation() -> None:
    grid, _ = organized_scan(8, 32)
    payload = bytearray(
        codec.encode((grid.astype(np.float64) @ _rot(np.ones(3), 1.0).T).astype(np.float32), "range-image")
    )
    off = HEADER_BYTES + 8
    payload[off : off + 8] = struct.pack("<d", 3.0)  # R[0, 0] = 3: not a rotation
    with pytest.raises(CodecError, match="rotation"):
        codec.decode(bytes(payload))
    with pytest.raises(CodecError, match="orthonormal"):
        codec.encode_range_image(np.ones((2, 4)), np.zeros(2), 4, rotation=np.eye(3) * 2)


def test_zstd_q_keeps_a_smooth_sensor_order() -> None:
    grid, r = organized_scan(64, 512)
    pts = grid[r > 0]
    shuffled = pts[np.random.default_rng(0).permutation(len(pts))]
    # Sensor order is smoother than a Morton sort here; a shuffled cloud gets the sort.
    assert len(codec.encode(pts)) < len(codec.encode(shuffled))
