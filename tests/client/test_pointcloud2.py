"""The PointCloud2 payload: what a ROS 2 node forwards decodes to its points and times."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pytest

from soar_client import codec, pointcloud2
from soar_client.codec import CodecError

CT = codec.ROS_CONTENT_TYPE


def _ouster_like_cloud(height: int = 4, width: int = 50, seed: int = 0) -> tuple[SimpleNamespace, np.ndarray]:
    """An organized cloud as the Ouster ROS driver publishes it: x, y, z, intensity float32,
    t uint32 ns, reflectivity uint16, padding; NaN rows for no return."""
    rng = np.random.default_rng(seed)
    dtype = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "t", "reflectivity"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
            "offsets": [0, 4, 8, 16, 20, 24],
            "itemsize": 48,
        }
    )
    rec = np.zeros(height * width, dtype)
    xyz = rng.normal(0, 20, (height * width, 3)).astype(np.float32)
    xyz[::7] = np.nan
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["t"] = np.tile(np.arange(width) * 97_656, height)  # ns within the sweep
    fields = [
        SimpleNamespace(name=n, offset=o, datatype=d, count=1)
        for n, o, d in [
            ("x", 0, 7),
            ("y", 4, 7),
            ("z", 8, 7),
            ("intensity", 16, 7),
            ("t", 20, 6),
            ("reflectivity", 24, 4),
        ]
    ]
    row_step = width * 48 + 16  # rows padded: row_step is honoured
    data = np.zeros((height, row_step), np.uint8)
    data[:, : width * 48] = rec.view(np.uint8).reshape(height, width * 48)
    msg = SimpleNamespace(
        height=height, width=width, fields=fields, is_bigendian=False, point_step=48, row_step=row_step,
        data=data.tobytes(), is_dense=False,
    )  # fmt: skip
    return msg, rec


def test_a_drivers_cloud_round_trips_with_its_times() -> None:
    msg, rec = _ouster_like_cloud()
    scan = codec.decode_scan(pointcloud2.from_message(msg), content_type=CT)
    finite = np.isfinite(rec["x"])
    np.testing.assert_array_equal(scan.points, np.stack([rec["x"], rec["y"], rec["z"]], 1)[finite])
    assert scan.times is not None
    np.testing.assert_allclose(scan.times, rec["t"][finite] * 1e-9, atol=1e-9)


def test_points_and_float_seconds() -> None:
    pts = np.random.default_rng(1).normal(0, 10, (300, 3)).astype(np.float32)
    t = np.linspace(0, 0.1, 300)
    scan = codec.decode_scan(pointcloud2.encode(pts, t), content_type=CT + "; charset=binary")
    np.testing.assert_array_equal(scan.points, pts)
    assert scan.times is not None and np.abs(scan.times - t).max() < 1e-7
    assert codec.decode_scan(pointcloud2.encode(pts), content_type=CT).times is None


def test_absolute_stamps_become_seconds_within_the_sweep() -> None:
    pts = np.ones((10, 3), np.float32)
    stamps = 1_700_000_000.0 + np.arange(10) * 1e-3  # a Hesai-style float64 epoch stamp
    rec = np.zeros(10, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("timestamp", "<f8")])
    rec["x"], rec["y"], rec["z"], rec["timestamp"] = *pts.T, stamps
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("timestamp", 12, 8, 1)]
    payload = pointcloud2.encode_buffer(rec.tobytes(), fields, width=10, point_step=20)
    scan = codec.decode_scan(payload, content_type=CT)
    assert scan.times is not None
    np.testing.assert_allclose(scan.times, np.arange(10) * 1e-3, atol=1e-6)


def _head(payload: bytes) -> list:
    return list(struct.unpack_from("<4sBBHIIII", payload, 0))


def _with(payload: bytes, **changes: int | bytes) -> bytes:
    names = ["magic", "version", "bigendian", "nfields", "height", "width", "point_step", "row_step"]
    values = _head(payload)
    for k, v in changes.items():
        values[names.index(k)] = v
    return struct.pack("<4sBBHIIII", *values) + payload[24:]


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"magic": b"PC2X"}, "magic"),
        ({"version": 2}, "version"),
        ({"bigendian": 1}, "big-endian"),
        ({"nfields": 65}, "fields"),
        ({"width": 10**6}, "limit"),
        ({"point_step": 0}, "point_step"),
        ({"point_step": 8}, "does not fit|row_step"),
        ({"row_step": 1}, "row_step"),
        ({"height": 2}, "declares"),
        ({"nfields": 2}, "no 'z' field"),
    ],
)
def test_lying_headers_are_refused(changes: dict, match: str) -> None:
    good = pointcloud2.encode(np.ones((100, 3), np.float32), np.zeros(100))
    with pytest.raises(CodecError, match=match):
        codec.decode_scan(_with(good, **changes), content_type=CT, max_points=1000)


def test_a_small_payload_declaring_gigabytes_is_refused_before_allocating() -> None:
    good = pointcloud2.encode(np.ones((100, 3), np.float32))
    bomb = _with(good, height=40_000, width=10, point_step=4096, row_step=40_960)  # 1.6 GB
    with pytest.raises(CodecError, match="bytes of data, more than"):
        codec.decode_scan(bomb, content_type=CT)


def test_bad_fields_and_bodies_are_refused() -> None:
    data = np.zeros(4 * 16, np.uint8).tobytes()
    for fields, match in [
        ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 6, 1)], "datatype"),
        ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 14, 7, 1)], "does not fit"),
        ([("x", 0, 7, 1), ("y", 4, 7, 1)], "no 'z'"),
    ]:
        with pytest.raises(CodecError, match=match):
            codec.decode_scan(
                pointcloud2.encode_buffer(data, fields, width=4, point_step=16), content_type=CT
            )
    good = pointcloud2.encode(np.ones((50, 3), np.float32))
    for cut in range(0, len(good), 7):
        with pytest.raises(CodecError):
            codec.decode_scan(good[:cut], content_type=CT)
    with pytest.raises(CodecError, match="limit"):
        codec.decode_scan(good, content_type=CT, max_bytes=10)
    with pytest.raises(CodecError, match="height \\* row_step"):
        pointcloud2.encode_buffer(b"\0" * 5, [("x", 0, 7, 1)], width=1, point_step=12)


def test_corrupt_payloads_raise_codec_errors_only() -> None:
    msg, _ = _ouster_like_cloud()
    good = pointcloud2.from_message(msg)
    rng = np.random.default_rng(3)
    for _ in range(300):
        bad = bytearray(good)
        for i in rng.integers(0, len(bad), int(rng.integers(1, 4))):
            bad[i] = int(rng.integers(0, 256))
        try:
            scan = codec.decode_scan(bytes(bad), content_type=CT)
        except CodecError:
            continue
        assert np.isfinite(scan.points).all()


def _timed_cloud(name: str, times: np.ndarray) -> SimpleNamespace:
    """An unorganized float32 x, y, z cloud with a float64 per-point time field ``name``."""
    rec = np.zeros(len(times), [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (name, "<f8")])
    rec["x"], rec[name] = 1.0, times
    fields = [SimpleNamespace(name=n, offset=4 * i, datatype=7 if i < 3 else 8, count=1) for i, n in
              enumerate(["x", "y", "z", name])]  # fmt: skip
    return SimpleNamespace(
        height=1, width=len(times), fields=fields, is_bigendian=False, point_step=20,
        row_step=20 * len(times), data=rec.tobytes(), is_dense=True,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("name", "times"),
    [
        # Livox's driver: float64 `timestamp` in nanoseconds, absolute (read as seconds, the
        # sweep spanned 9.99e7 s) or from the sweep's start.
        ("timestamp", 1.7e18 + np.arange(1000) * 1e5),
        ("timestamp", np.arange(1000) * 1e5),
        # An unsynced clock: float64 seconds since the sensor booted.
        ("time", 991.6 + np.arange(1000) * 1e-4),
    ],
    ids=["livox-absolute-ns", "livox-relative-ns", "boot-clock-s"],
)
def test_float_times_in_nanoseconds_or_on_another_clock_become_seconds_within_the_sweep(
    name: str, times: np.ndarray
) -> None:
    want = np.arange(1000) * 1e-4  # a 0.1 s sweep
    msg = _timed_cloud(name, times)
    forwarded = codec.decode_scan(pointcloud2.from_message(msg), content_type=CT)
    for scan in (pointcloud2.message_cloud(msg), forwarded):  # a bag's cloud, and one forwarded
        assert scan.times is not None
        np.testing.assert_allclose(scan.times, want, atol=1e-6)
        codec.encode(scan.points, times=scan.times)  # and the time channel takes them
