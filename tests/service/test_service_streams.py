"""Open streams hold no thread: a thousand idle LocalizeStream calls leave health and unary
calls answering, and the stream limits refuse past them with RESOURCE_EXHAUSTED."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from typing import Any

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from support import maps as testing
from support.service import running_service, synthetic_points

from soar_client.codec import encode
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc

IDLE = 1000
CONNECTIONS = 4
# One connection each: channels that share the global subchannel pool share one TCP connection.
OWN_CONNECTION = [("grpc.use_local_subchannel_pool", 1)]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Any:
    store = tmp_path_factory.mktemp("store")
    testing.make_tiny_map(store, "tiny")
    return store


@pytest.fixture(scope="module")
def service(store: Any) -> Iterator[Any]:
    with running_service(
        store, preload=["tiny"], max_streams=IDLE + 50, max_streams_per_connection=IDLE
    ) as svc:
        assert svc.registry.wait_ready(60)
        yield svc


async def _wait_open(svc: Any, n: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while svc.grpc.streams.open_streams < n:
        assert time.monotonic() < deadline, f"only {svc.grpc.streams.open_streams} of {n} streams opened"
        await asyncio.sleep(0.05)


async def _idle_streams_then_calls(svc: Any) -> dict[str, float]:
    target = svc.grpc_target
    channels = [grpc.aio.insecure_channel(target, options=OWN_CONNECTION) for _ in range(CONNECTIONS)]
    calls = []
    try:
        for i in range(IDLE):
            calls.append(pb_grpc.LocalizationServiceStub(channels[i % CONNECTIONS]).LocalizeStream())
        await _wait_open(svc, IDLE)
        async with grpc.aio.insecure_channel(svc.grpc_target, options=OWN_CONNECTION) as probe:
            health = health_pb2_grpc.HealthStub(probe)
            stub = pb_grpc.LocalizationServiceStub(probe)
            t0 = time.perf_counter()
            status = (await health.Check(health_pb2.HealthCheckRequest(), timeout=5)).status
            t1 = time.perf_counter()
            maps = (await stub.ListMaps(pb.ListMapsRequest(), timeout=5)).maps
            t2 = time.perf_counter()
            assert status == health_pb2.HealthCheckResponse.SERVING
            assert [m.map_id for m in maps] == ["tiny"]
        # An idle stream still works when it speaks.
        scan = pb.Scan(payload=encode(synthetic_points()))
        await calls[7].write(pb.LocalizeStreamRequest(map_id="tiny", request_id="late", scan=scan))
        answer = await asyncio.wait_for(calls[7].read(), 60)
        assert answer.request_id == "late" and answer.WhichOneof("outcome") == "result"
        return {"health_ms": 1000 * (t1 - t0), "list_ms": 1000 * (t2 - t1)}
    finally:
        for call in calls:
            call.cancel()
        for ch in channels:
            await ch.close()


@pytest.mark.slow
def test_a_thousand_idle_streams_leave_health_and_unary_calls_answering(service: Any) -> None:
    times = asyncio.run(_idle_streams_then_calls(service))
    # Answered at all is the behaviour; bench/fleet.py measures how fast.
    assert times["health_ms"] < 5000 and times["list_ms"] < 5000
    deadline = time.monotonic() + 10
    while service.grpc.streams.open_streams and time.monotonic() < deadline:
        time.sleep(0.05)
    assert service.grpc.streams.open_streams == 0  # cancelled streams give their slots back


async def _over_the_limits(svc: Any) -> None:
    async with grpc.aio.insecure_channel(svc.grpc_target, options=OWN_CONNECTION) as ch:
        stub = pb_grpc.LocalizationServiceStub(ch)
        held = [stub.LocalizeStream() for _ in range(2)]
        await _wait_open(svc, 2)
        extra = stub.LocalizeStream()
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await asyncio.wait_for(extra.read(), 10)
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "max_streams_per_connection" in info.value.details()
        async with grpc.aio.insecure_channel(svc.grpc_target, options=OWN_CONNECTION) as other:
            third = pb_grpc.LocalizationServiceStub(other).LocalizeStream()
            await _wait_open(svc, 3)
            fourth = pb_grpc.LocalizationServiceStub(other).LocalizeStream()
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await asyncio.wait_for(fourth.read(), 10)
            assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "max_streams)" in info.value.details()
            third.cancel()
        # Unary calls are not streams: they still answer.
        assert (await stub.ListMaps(pb.ListMapsRequest(), timeout=5)).maps
        for call in held:
            call.cancel()


def test_stream_limits_refuse_with_resource_exhausted(store: Any) -> None:
    with running_service(store, max_streams=3, max_streams_per_connection=2) as svc:
        asyncio.run(_over_the_limits(svc))
