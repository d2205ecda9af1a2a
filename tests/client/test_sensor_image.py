"""Sensor range images: real Ouster geometry, intrinsics sent once, and hostile payloads."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from soar_client import codec
from soar_client.codec import CodecError
from soar_client.sensor_image import SensorCache, SensorIntrinsics, UnknownSensorError

DATA = Path(__file__).resolve().parents[1] / "data" / "ouster"
OS1_META = DATA / "OS-1-128_v2.3.0_1024x10.json"


@pytest.fixture(scope="module")
def os1() -> tuple[SensorIntrinsics, dict]:
    frame = dict(np.load(DATA / "os1-128_frame0.npz"))
    return SensorIntrinsics.from_ouster(json.loads(OS1_META.read_text())), frame


def test_ouster_metadata_gives_the_sdk_points(os1: tuple[SensorIntrinsics, dict]) -> None:
    intr, frame = os1
    cells = frame["sample_cells"]
    r = frame["range_mm"].reshape(-1)[cells] / 1000.0
    pts = intr.points(r, cells)
    # The SDK's XYZLut (float64) against the model carried as float32 beam tables.
    assert np.abs(pts - frame["sample_xyz"]).max() < 2e-5
    # The beam origins are off the axis: rays through one point miss the SDK's points by
    # millimetres (the per-beam azimuths, which no one angle per column holds, by metres).
    on_axis = SensorIntrinsics(
        intr.directions, np.zeros_like(intr.origins), intr.columns, intr.encoder0_rad,
        intr.encoder_step_rad, intr.pixel_shift, intr.lidar_to_sensor,
    )  # fmt: skip
    assert np.abs(on_axis.points(r, cells) - frame["sample_xyz"]).max() > 0.004


def test_real_scan_round_trip_within_half_a_step(os1: tuple[SensorIntrinsics, dict]) -> None:
    intr, frame = os1
    ranges = frame["range_mm"] / 1000.0
    valid = ranges > 0
    payload = codec.encode_sensor_range(ranges, intr, step=0.02)
    scan = codec.decode_scan(payload, sensors=SensorCache())
    want = intr.points(ranges.reshape(-1)[np.flatnonzero(valid)], np.flatnonzero(valid))
    assert scan.points.shape == (int(valid.sum()), 3) and scan.points.dtype == np.float32
    assert np.abs(scan.points - want).max() <= 0.01 + 1e-4  # step / 2 along the ray
    # Far smaller than raw float32 (the bench measures the figure; this only guards it).
    assert len(payload) * 15 < 12 * int(valid.sum())


def test_native_step_is_lossless(os1: tuple[SensorIntrinsics, dict]) -> None:
    intr, frame = os1
    ranges = frame["range_mm"] / 1000.0  # this profile reports ranges in 8 mm units
    assert (frame["range_mm"] % 8 == 0).all()
    scan = codec.decode_scan(codec.encode_sensor_range(ranges, intr, step=0.008), sensors=SensorCache())
    cells = np.flatnonzero(ranges.reshape(-1) > 0)
    np.testing.assert_allclose(scan.points, intr.points(ranges.reshape(-1)[cells], cells), atol=2e-5)


def test_column_times_and_reflectivity_ride_along(os1: tuple[SensorIntrinsics, dict]) -> None:
    intr, frame = os1
    ranges = frame["range_mm"] / 1000.0
    ts = frame["column_timestamps_ns"].astype(np.float64)
    col_t = (ts - ts[0]) * 1e-9
    payload = codec.encode_sensor_range(ranges, intr, reflectivity=frame["reflectivity"], column_times=col_t)
    scan = codec.decode_scan(payload, sensors=SensorCache())
    valid = ranges > 0
    per_cell = col_t[intr.measurement_columns()][valid]
    assert scan.times is not None and np.abs(scan.times - per_cell).max() <= 0.5e-6 + 1e-7
    assert scan.reflectivity is not None
    np.testing.assert_array_equal(scan.reflectivity, frame["reflectivity"][valid])
    # One time per firing column costs far less than one per point.
    per_point = codec.encode_sensor_range(
        ranges, intr, times=np.broadcast_to(col_t[intr.measurement_columns()], ranges.shape)
    )
    plain = codec.encode_sensor_range(ranges, intr)
    with_cols = codec.encode_sensor_range(ranges, intr, column_times=col_t)
    assert len(with_cols) - len(plain) < 0.2 * (len(per_point) - len(plain))


def test_intrinsics_are_sent_once_then_named_by_id(os1: tuple[SensorIntrinsics, dict]) -> None:
    intr, frame = os1
    ranges = frame["range_mm"] / 1000.0
    server = SensorCache(capacity=4)
    enc = codec.SensorEncoder(intr)
    first, second = enc.encode(ranges), enc.encode(ranges)
    assert codec.peek_header(first).flags & codec.FLAG_INTRINSICS
    assert not codec.peek_header(second).flags & codec.FLAG_INTRINSICS
    assert len(first) - len(second) == len(intr.block)
    with pytest.raises(UnknownSensorError, match="resend the scan with the sensor's intrinsics") as err:
        codec.decode_scan(second, sensors=server)  # a server that never saw the first one
    assert codec.is_unknown_sensor(str(err.value))
    a = codec.decode_scan(first, sensors=server)
    b = codec.decode_scan(second, sensors=server)
    np.testing.assert_array_equal(a.points, b.points)
    enc.forget()  # what a client does on that error
    assert codec.peek_header(enc.encode(ranges)).flags & codec.FLAG_INTRINSICS


def test_the_cache_is_bounded_least_recently_used_first() -> None:
    def sensor(k: int) -> SensorIntrinsics:
        return SensorIntrinsics.from_beam_table(np.linspace(-15, 15 + k, 16), np.zeros(16), 64)

    cache = SensorCache(capacity=2)
    s0, s1, s2 = sensor(0), sensor(1), sensor(2)
    assert len({s0.sensor_id, s1.sensor_id, s2.sensor_id}) == 3
    cache.put(s0)
    cache.put(s1)
    cache.get(s0.sensor_id)  # used: s1 is now the oldest
    cache.put(s2)
    assert s0.sensor_id in cache and s2.sensor_id in cache and s1.sensor_id not in cache
    assert len(cache) == 2
    with pytest.raises(UnknownSensorError, match="cache of 2"):
        cache.get(s1.sensor_id)


def _spinner() -> tuple[SensorIntrinsics, np.ndarray]:
    """A 16-beam spinner with per-beam azimuth offsets and vertical origin offsets, and a
    scan of a ground plane 20 m below it."""
    el = np.linspace(-30.0, 10.0, 16)
    intr = SensorIntrinsics.from_beam_table(
        el,
        np.tile([-3.0, 3.0], 8),
        360,
        vertical_offsets_m=np.linspace(-0.02, 0.02, 16),
        horizontal_offsets_m=np.full(16, 0.01),
        clockwise=True,
        lidar_to_sensor=np.array([[0, -1, 0, 0.1], [1, 0, 0, 0], [0, 0, 1, 0.05], [0, 0, 0, 1.0]]),
    )
    ranges = np.where(el[:, None] < -2, 20.0 / np.sin(np.deg2rad(-el))[:, None], 0.0) * np.ones((1, 360))
    return intr, ranges


def test_any_beam_table_round_trips_and_inverts() -> None:
    intr, ranges = _spinner()
    grid = intr.points(ranges.reshape(-1)).reshape(16, 360, 3)
    grid[ranges == 0] = 0.0
    np.testing.assert_allclose(intr.ranges_from_points(grid), ranges, atol=1e-5)
    scan = codec.decode_scan(codec.encode_sensor_range(ranges, intr, step=0.01), sensors=SensorCache())
    assert np.abs(scan.points - grid[ranges > 0]).max() <= 0.005 + 1e-5
    # Points that are not on this sensor's rays are refused, not silently bent onto them.
    with pytest.raises(CodecError, match="not on this sensor's rays"):
        intr.ranges_from_points(grid + np.array([0.0, 0.3, 0.0]))


def test_intrinsics_are_checked() -> None:
    with pytest.raises(CodecError, match="unit"):
        SensorIntrinsics(np.ones((4, 3)), np.zeros((4, 3)), 64)
    with pytest.raises(CodecError, match="pixel_shift"):
        SensorIntrinsics(np.tile([1.0, 0, 0], (4, 1)), np.zeros((4, 3)), 64, pixel_shift=np.full(4, 64))
    with pytest.raises(CodecError, match="orthonormal"):
        SensorIntrinsics(np.tile([1.0, 0, 0], (4, 1)), np.zeros((4, 3)), 64, lidar_to_sensor=2 * np.eye(4))
    with pytest.raises(CodecError, match="not Ouster sensor metadata"):
        SensorIntrinsics.from_ouster({"beam_altitude_angles": [1.0]})
    block = _spinner()[0].block
    assert SensorIntrinsics.from_block(block).sensor_id == _spinner()[0].sensor_id
    with pytest.raises(CodecError, match="does not hold"):
        SensorIntrinsics.from_block(block[:-1])


def test_tampered_or_mismatched_payloads_are_refused() -> None:
    intr, ranges = _spinner()
    good = codec.encode_sensor_range(ranges, intr)
    h = codec.peek_header(good)
    start = codec.HEADER_BYTES + h.param_bytes - len(intr.block)
    bad = bytearray(good)
    bad[start + 100] ^= 0x40  # a beam's direction changed in flight
    with pytest.raises(CodecError, match="hash to"):
        codec.decode_scan(bytes(bad), sensors=SensorCache())
    # An id whose cached intrinsics are another shape.
    cache = SensorCache()
    cache.put(intr)
    other = bytearray(codec.encode_sensor_range(ranges, intr, send_intrinsics=False))
    struct.pack_into("<II", other, codec.HEADER_BYTES + 8, 16, 180)
    with pytest.raises(CodecError):
        codec.decode_scan(bytes(other), sensors=cache)
    # Too many cells for the decoder's limit, refused before anything is inflated.
    with pytest.raises(CodecError, match="exceeds the limit"):
        codec.decode_scan(good, sensors=SensorCache(), max_cells=1000)
    # Ranges that do not fit the sensor.
    with pytest.raises(CodecError, match="do not fit"):
        codec.encode_sensor_range(ranges[:, :100], intr)


def test_corrupt_sensor_payloads_raise_codec_errors_only() -> None:
    intr, ranges = _spinner()
    good = codec.encode_sensor_range(ranges, intr, column_times=np.arange(360) * 1e-4)
    rng = np.random.default_rng(0)
    for _ in range(300):
        bad = bytearray(good)
        for i in rng.integers(0, len(bad), int(rng.integers(1, 4))):
            bad[i] = int(rng.integers(0, 256))
        try:
            scan = codec.decode_scan(bytes(bad), sensors=SensorCache())
        except CodecError:
            continue
        assert np.isfinite(scan.points).all()
    for cut in range(0, len(good), max(1, len(good) // 50)):
        with pytest.raises(CodecError):
            codec.decode_scan(good[:cut], sensors=SensorCache())


def test_encoder_angle_follows_the_firing_column() -> None:
    intr, _ = _spinner()
    ranges = np.zeros((16, 360))
    ranges[0, 0] = 10.0
    shifted = SensorIntrinsics(
        intr.directions, intr.origins, 360, intr.encoder0_rad, intr.encoder_step_rad,
        np.full(16, 90), intr.lidar_to_sensor,
    )  # fmt: skip
    a = intr.points(ranges.reshape(-1)[:1], np.array([0]))
    b = shifted.points(ranges.reshape(-1)[:1], np.array([90]))  # the same firing column
    np.testing.assert_allclose(a, b, atol=1e-9)
    assert math.isclose(intr.encoder_step_rad, -2 * math.pi / 360)


def test_auto_sends_a_known_sensor_as_its_range_channel(os1: tuple[SensorIntrinsics, dict]) -> None:
    from soar_client.prepare import prepare_query
    from soar_client.results import MapInfo

    intr, frame = os1
    ranges = frame["range_mm"] / 1000.0
    cells = np.arange(ranges.size)
    grid = intr.points(ranges.reshape(-1), cells).reshape(*ranges.shape, 3)
    grid[ranges == 0] = 0.0
    info = MapInfo("m", "v1", ("v1",), True, True, 0.3, 1.0, 60.0, "cpu", 0)
    enc = codec.SensorEncoder(intr)
    first = prepare_query(grid, info, sensor=enc, ranges=ranges)
    again = prepare_query(grid, info, sensor=enc)  # ranges measured from the points
    assert first.encoding == again.encoding == "sensor-range"
    # The intrinsics once (ranges measured from float32 points differ by micrometres, so a
    # few cells round the other way: the sizes agree only about).
    assert codec.peek_header(first.payload).flags & codec.FLAG_INTRINSICS
    assert not codec.peek_header(again.payload).flags & codec.FLAG_INTRINSICS
    assert first.with_intrinsics and not again.with_intrinsics  # what a client decides on
    assert abs(len(first.payload) - len(again.payload) - len(intr.block)) < 1000
    server = SensorCache()
    a = codec.decode_scan(first.payload, sensors=server)
    b = codec.decode_scan(again.payload, sensors=server)
    dist = np.linalg.norm(a.points, axis=1)
    # Cropped to the map's range (on the ranges: within the beam origin's few cm of it).
    assert dist.min() >= 1.0 - 0.06 and dist.max() <= 60.0 + 0.06
    assert first.num_points == len(a.points) < int((ranges > 0).sum())
    assert abs(len(a.points) - len(b.points)) < 20  # the crop's edge, micrometres apart
    # Forcing another encoding still works; a fast link still gets raw float32.
    assert prepare_query(grid, info, sensor=enc, encoding="zstd-q").encoding == "zstd-q"
    assert prepare_query(grid, info, sensor=enc, encoding="auto").encoding == "sensor-range"
    assert prepare_query(grid, info, sensor=enc, bandwidth_kbps=2e6).encoding == "raw-f32"
    with pytest.raises(CodecError, match="intrinsics"):
        prepare_query(grid, info, encoding="sensor-range")


def test_auto_with_a_sensor_sends_column_times(os1: tuple[SensorIntrinsics, dict]) -> None:
    from soar_client.prepare import prepare_query

    intr, frame = os1
    ranges = frame["range_mm"] / 1000.0
    grid = intr.points(ranges.reshape(-1)).reshape(*ranges.shape, 3)
    ts = frame["column_timestamps_ns"].astype(np.float64)
    col_t = (ts - ts[0]) * 1e-9
    q = prepare_query(grid, None, sensor=codec.SensorEncoder(intr), ranges=ranges, times=col_t)
    h = codec.peek_header(q.payload)
    assert h.flags & codec.FLAG_COLUMN_TIMES
    scan = codec.decode_scan(q.payload, sensors=SensorCache())
    assert scan.times is not None
    assert np.abs(scan.times - col_t[intr.measurement_columns()][ranges > 0]).max() < 1e-6
