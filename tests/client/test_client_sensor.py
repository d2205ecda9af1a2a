"""``Client.localize`` / ``AsyncClient.localize`` with a known sensor, against the real
service on loopback: an organized scan goes as ``sensor-range`` by itself, the intrinsics
with the first scan of a client and the id alone after it; when the server has lost them
(a restart, here its cache cleared) the client sends the scan again with them, once."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from support.sensors import spinner

from soar_client import AsyncClient, Client, codec
from soar_client.sensor_image import SensorIntrinsics, block_bytes


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from support.maps import make_tiny_map
    from support.service import running_service

    store = tmp_path_factory.mktemp("store")
    make_tiny_map(store, "tiny")
    with running_service(store) as svc:
        yield svc


def _sensor(seed: float) -> tuple[SensorIntrinsics, np.ndarray]:
    """A 16-beam spinner of its own id (``seed`` turns its encoder) and an organized scan of it:
    the lower half of the beams returns at 30 m."""
    intr, ranges = spinner(seed)
    grid = intr.points(ranges).astype(np.float32).reshape(16, 360, 3)
    grid[ranges <= 0] = 0.0
    return intr, grid


def _refusals(service: Any) -> float:
    """FAILED_PRECONDITION answers the server counted for the map over gRPC."""
    labels = {"map_id": "tiny", "code": "FAILED_PRECONDITION", "transport": "grpc"}
    return service.metrics.prom.get_sample_value("soar_requests_total", labels) or 0.0


def test_organized_scan_of_a_known_sensor_goes_as_sensor_range(service: Any) -> None:
    intr, grid = _sensor(11.0)
    with Client(service.grpc_target, timeout=30.0) as c:
        first = c.localize("tiny", grid, sensor=intr)
        second = c.localize("tiny", grid, sensor=intr, encoding="auto")
    assert first.encoding == second.encoding == "sensor-range"
    assert first.num_points == second.num_points == 8 * 360
    # The first carried the intrinsics block, the second the id alone.
    assert first.bytes_sent - second.bytes_sent >= block_bytes(16)
    assert intr.sensor_id in codec.SENSORS
    with Client(service.grpc_target, timeout=30.0) as other:  # a new client sends them again
        assert other.localize("tiny", grid, sensor=intr).bytes_sent == first.bytes_sent


def test_a_server_that_lost_the_intrinsics_gets_them_again(service: Any) -> None:
    intr, grid = _sensor(12.0)
    with Client(service.grpc_target, timeout=30.0) as c:
        sent = c.localize("tiny", grid, sensor=intr).bytes_sent
        before = _refusals(service)
        codec.SENSORS.clear()  # what a restarted server holds
        res = c.localize("tiny", grid, sensor=intr)
        assert res.num_points == 8 * 360 and res.encoding == "sensor-range"
        assert _refusals(service) == before + 1  # the id alone was refused, once
        assert intr.sensor_id in codec.SENSORS  # and the resend carried the intrinsics
        assert res.bytes_sent > sent  # both requests went over the link
        again = c.localize("tiny", grid, sensor=intr)  # known again: the id alone, no refusal
        assert _refusals(service) == before + 1 and again.bytes_sent < sent


def test_the_async_client_resends_the_intrinsics_too(service: Any) -> None:
    intr, grid = _sensor(13.0)

    async def main() -> None:
        async with AsyncClient(service.grpc_target, timeout=30.0) as c:
            first = await c.localize("tiny", grid, sensor=intr)
            codec.SENSORS.clear()
            before = _refusals(service)
            res = await c.localize("tiny", grid, sensor=intr)
            assert res.encoding == first.encoding == "sensor-range" and res.num_points == 8 * 360
            assert _refusals(service) == before + 1 and intr.sensor_id in codec.SENSORS

    asyncio.run(main())


def test_a_scan_of_another_shape_or_a_forced_encoding_skips_the_sensor(service: Any) -> None:
    intr, grid = _sensor(14.0)
    with Client(service.grpc_target, timeout=30.0) as c:
        flat = c.localize("tiny", grid[grid.any(axis=2)], sensor=intr)  # (N, 3): not organized
        forced = c.localize("tiny", grid, sensor=intr, encoding="zstd-q")
    assert flat.encoding != "sensor-range" and forced.encoding == "zstd-q"
    assert intr.sensor_id not in codec.SENSORS


def test_a_stream_sends_a_sensor_scan_as_sensor_range_even_to_a_server_that_lost_it(service: Any) -> None:
    # Each SensorScan carries the intrinsics: a stream needs no resend after a restart.
    from soar_client.stream import SensorScan

    intr, grid = _sensor(14.0)
    ranges = np.linalg.norm(grid, axis=2)
    with Client(service.grpc_target, timeout=30.0) as c:
        plain = list(c.localize_stream("tiny", [("p", grid.reshape(-1, 3)[ranges.reshape(-1) > 0])]))
        before = _refusals(service)
        items = []
        for k in range(2):
            codec.SENSORS.clear()  # what a restarted server holds
            items += list(c.localize_stream("tiny", [(f"s{k}", SensorScan(grid, intr, ranges), None)]))
    assert [it.error for it in items] == [None, None] and _refusals(service) == before
    assert all(it.result is not None and it.result.num_points == 8 * 360 for it in items)
    assert intr.sensor_id in codec.SENSORS  # the server decoded a sensor-range payload's intrinsics
    assert max(it.bytes_sent for it in items) < plain[0].bytes_sent
