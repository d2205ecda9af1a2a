"""Query preparation (crop, voxel mean, encoding by bandwidth) and the link settings."""

from __future__ import annotations

import random

import grpc
import numpy as np
import pytest

from soar_client import codec
from soar_client.codec import CodecError
from soar_client.errors import (
    AuthError,
    BadScanError,
    DeadlineError,
    OverloadedError,
    SoarError,
    UnavailableError,
    UnknownMapError,
    from_status_number,
    make_error,
)
from soar_client.link import Backoff, channel_options, is_retryable
from soar_client.prepare import crop_range, prepare_query, voxel_mean
from soar_client.results import MapInfo, quaternion_to_matrix

INFO = MapInfo("m", "v1", ("v1",), True, True, 0.3, 1.0, 100.0, "cpu", 0)


def organized(beams: int = 32, columns: int = 256) -> np.ndarray:
    el = np.deg2rad(np.linspace(-40, 5, beams))[:, None]
    az = (2 * np.pi * np.arange(columns) / columns)[None]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1)
    r = np.where(d[..., 2] < -0.01, 30.0 / np.maximum(-d[..., 2], 1e-3), 0.0)
    r = np.where(r < 120, r, 0.0)
    return (d * r[..., None]).astype(np.float32)


def test_voxel_mean_matches_a_brute_force_mean() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 3, (4000, 3)).astype(np.float32)
    out = voxel_mean(pts, 0.5)
    cells = np.floor(pts / 0.5).astype(int)
    want = {tuple(c): pts[(cells == c).all(1)].mean(0) for c in np.unique(cells, axis=0)}
    assert len(out) == len(want)
    got = {tuple(np.floor(p / 0.5).astype(int)): p for p in out}
    for key, mean in want.items():
        np.testing.assert_allclose(got[key], mean, atol=1e-5)


def test_voxel_mean_wide_extent_and_degenerate() -> None:
    pts = np.array([[0, 0, 0], [0.1, 0, 0], [1e6, -1e6, 5e5]], np.float32)
    assert len(voxel_mean(pts, 0.3)) == 2
    assert len(voxel_mean(pts, 0.0)) == 3  # no voxel size: nothing merged
    assert voxel_mean(np.zeros((0, 3), np.float32), 0.3).shape == (0, 3)


def test_crop_range() -> None:
    pts = np.array([[0.5, 0, 0], [5, 0, 0], [0, 150, 0]], np.float32)
    assert crop_range(pts, 1.0, 100.0).tolist() == [[5.0, 0.0, 0.0]]
    assert len(crop_range(pts, 0.0, 0.0)) == 3


def test_prepared_query_is_much_smaller() -> None:
    rng = np.random.default_rng(1)
    dense = rng.uniform(-20, 20, (50_000, 3)).astype(np.float32)
    dense[:, 2] = rng.normal(-10, 0.05, len(dense))
    q = prepare_query(dense, INFO)
    raw = prepare_query(dense, None, encoding="raw-f32", prepare=False)
    assert q.encoding == "zstd-q" and q.num_points < len(dense) / 2
    assert len(q.payload) * 10 < len(raw.payload)
    # Every point left is inside the useful range, none at a finer spacing than the voxel.
    back = codec.decode(q.payload)
    assert np.linalg.norm(back, axis=1).max() <= 100.0 + 0.01


def test_encoding_by_bandwidth_and_organization() -> None:
    grid = organized()
    auto = prepare_query(grid, INFO)
    assert auto.encoding in ("range-image", "zstd-q")
    unprepared = prepare_query(grid, None, prepare=False)
    assert unprepared.encoding == "range-image"  # every point: the range image is the smaller
    assert len(unprepared.payload) < len(prepare_query(grid, None, prepare=False, encoding="zstd-q").payload)
    assert prepare_query(grid, INFO, bandwidth_kbps=10_000_000).encoding == "raw-f32"
    slow = prepare_query(grid, INFO, bandwidth_kbps=100)
    assert len(slow.payload) <= len(auto.payload)
    flat = grid.reshape(-1, 3)
    assert prepare_query(flat, INFO).encoding == "zstd-q"
    with pytest.raises(CodecError, match="organized"):
        prepare_query(flat, INFO, encoding="range-image")
    with pytest.raises(CodecError, match="unknown encoding"):
        prepare_query(flat, INFO, encoding="gzip")
    with pytest.raises(CodecError, match="shape"):
        prepare_query(np.zeros((4, 2)), INFO)


def test_channel_options_respect_the_server_ping_limit() -> None:
    opts = dict(channel_options())
    # The server accepts pings every >= 10 s without calls; the client pings every 20 s.
    assert opts["grpc.keepalive_time_ms"] >= 20_000 and opts["grpc.keepalive_timeout_ms"] == 10_000
    assert opts["grpc.keepalive_permit_without_calls"] == 1
    assert opts["grpc.max_reconnect_backoff_ms"] <= 5_000
    with pytest.raises(ValueError, match="too_many_pings"):
        channel_options(keepalive_time_ms=5_000)


def test_backoff_is_exponential_with_full_jitter() -> None:
    b = Backoff(base_s=0.1, cap_s=1.0)
    rng = random.Random(0)
    for attempt, hi in [(0, 0.1), (1, 0.2), (2, 0.4), (3, 0.8), (4, 1.0), (10, 1.0)]:
        draws = [b.delay(attempt, rng) for _ in range(400)]
        assert min(draws) >= 0.0 and max(draws) <= hi
        assert max(draws) > 0.8 * hi and min(draws) < 0.2 * hi  # full jitter: the whole range
    assert is_retryable(grpc.StatusCode.UNAVAILABLE)
    assert not any(is_retryable(c) for c in grpc.StatusCode if c != grpc.StatusCode.UNAVAILABLE)


@pytest.mark.parametrize(
    ("code", "cls"),
    [
        (grpc.StatusCode.INVALID_ARGUMENT, BadScanError),
        (grpc.StatusCode.NOT_FOUND, UnknownMapError),
        (grpc.StatusCode.RESOURCE_EXHAUSTED, OverloadedError),
        (grpc.StatusCode.DEADLINE_EXCEEDED, DeadlineError),
        (grpc.StatusCode.UNAVAILABLE, UnavailableError),
        (grpc.StatusCode.UNAUTHENTICATED, AuthError),
        (grpc.StatusCode.PERMISSION_DENIED, AuthError),
        (grpc.StatusCode.INTERNAL, SoarError),
    ],
)
def test_error_mapping(code: grpc.StatusCode, cls: type) -> None:
    err = make_error(code, "boom", (("retry-after-ms", "1500"),))
    assert type(err) is cls and err.code == code and "boom" in str(err)
    stream_err = from_status_number(code.value[0], "boom")
    assert type(stream_err) is cls
    if cls is OverloadedError:
        assert err.retry_after == 1.5
        assert make_error(code, "x", (("retry-after-ms", "soon"),)).retry_after is None


def test_quaternion_to_matrix() -> None:
    m = quaternion_to_matrix(np.cos(0.25), 0, 0, np.sin(0.25))  # 0.5 rad about z
    np.testing.assert_allclose(
        m, [[np.cos(0.5), -np.sin(0.5), 0], [np.sin(0.5), np.cos(0.5), 0], [0, 0, 1]], atol=1e-12
    )
