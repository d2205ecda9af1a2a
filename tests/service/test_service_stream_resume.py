"""A LocalizeStream that survives its server: the real service on the demo (tiny) map behind a
grpc.aio relay in this test that ends streams mid-way with CANCELLED or UNAVAILABLE (as a
router does when its replica dies, or a server shutting down), or is killed and restarted on
its port. The client, sync and async with its default options, resumes: every scan answered
exactly once, in order, only unanswered scans resent; a stream its caller closed is not."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import AsyncIterator, Coroutine, Iterator, Sequence
from typing import Any

import grpc
import numpy as np
import pytest
from support import maps as testing
from support.service import running_service, synthetic_points

from soar_client import AsyncClient, Client, SoarError
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc

CANCELLED, UNAVAILABLE = grpc.StatusCode.CANCELLED, grpc.StatusCode.UNAVAILABLE


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    store = tmp_path_factory.mktemp("store")
    testing.make_tiny_map(store, "tiny")
    # One scan at a time per stream, so the answers come back in the order sent.
    with running_service(store, preload=["tiny"], stream_concurrency=1) as svc:
        assert svc.registry.wait_ready(60)
        yield svc


class _RelayServicer(pb_grpc.LocalizationServiceServicer):
    def __init__(self, relay: Relay) -> None:
        self.relay = relay

    async def GetMap(self, request: pb.GetMapRequest, context: Any) -> pb.GetMapResponse:
        return await self.relay.stub.GetMap(request, timeout=30)

    async def LocalizeStream(self, request_iterator: Any, context: Any) -> AsyncIterator[Any]:
        relay = self.relay
        k = len(relay.received)
        fault = relay.faults[k] if k < len(relay.faults) else None
        answered_before = set(relay.delivered)
        got: list[str] = []
        relay.received.append(got)
        upstream = relay.stub.LocalizeStream()

        async def forward() -> None:
            async for req in request_iterator:
                got.append(req.request_id)
                if req.request_id in answered_before:
                    relay.resent_answered.append(req.request_id)
                await upstream.write(req)
            await upstream.done_writing()

        pump = asyncio.create_task(forward())
        try:
            async for resp in upstream:
                if fault is not None and len(relay.delivered) - len(answered_before) == relay.after:
                    # This answer is lost with the stream: the client must send its scan again.
                    await context.abort(fault, f"relay: stream {k} ended mid-way")
                relay.delivered.add(resp.request_id)
                yield resp
        finally:
            pump.cancel()
            upstream.cancel()


class Relay:
    """A grpc.aio server on its own event loop thread, in front of ``upstream``: it forwards
    every call, ends stream k after ``after`` answers with ``faults[k]``, and records what
    each stream received."""

    def __init__(self, upstream: str, faults: Sequence[grpc.StatusCode] = (), after: int = 2) -> None:
        self.faults, self.after = list(faults), after
        self.received: list[list[str]] = []  # per stream, the request ids it got
        self.delivered: set[str] = set()  # request ids whose answer went to the client
        self.resent_answered: list[str] = []  # received again after their answer went out
        self.port = 0
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self._thread.start()
        self._run(self._open(upstream))
        self._run(self._start())

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def _run(self, coro: Coroutine[Any, Any, Any]) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(30)

    async def _open(self, upstream: str) -> None:
        self.channel = grpc.aio.insecure_channel(upstream)
        self.stub = pb_grpc.LocalizationServiceStub(self.channel)

    async def _start(self) -> None:
        self.server = grpc.aio.server()
        pb_grpc.add_LocalizationServiceServicer_to_server(_RelayServicer(self), self.server)
        self.port = self.server.add_insecure_port(f"127.0.0.1:{self.port}")  # the same port again
        await self.server.start()

    def restart(self) -> None:
        """Listen again on the same port, as a replica that came back."""
        self._run(self._start())

    def kill(self) -> None:
        """Stop at once: open streams are cut and new connections refused until restart()."""
        self._run(self.server.stop(0))

    def close(self) -> None:
        self.kill()
        self._run(self.channel.close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)


@pytest.fixture
def relay_of(service: Any) -> Iterator[Any]:
    relays: list[Relay] = []

    def make(faults: Sequence[grpc.StatusCode] = (), after: int = 2) -> Relay:
        relays.append(Relay(service.grpc_target, faults, after))
        return relays[-1]

    yield make
    for r in relays:
        r.close()


IDS = [f"s{i}" for i in range(8)]


def scans(delay_s: float = 0.0) -> Iterator[tuple[str, np.ndarray]]:
    for i, rid in enumerate(IDS):
        time.sleep(delay_s)
        yield rid, synthetic_points(2000, i)


def _answered_once_in_order(items: list[Any]) -> None:
    assert [it.request_id for it in items] == IDS  # each once, in the order sent
    assert all(it.ok for it in items), [str(it.error) for it in items if not it.ok]


def test_a_stream_cut_with_cancelled_then_unavailable_resumes(relay_of: Any) -> None:
    relay = relay_of([CANCELLED, UNAVAILABLE])
    with Client(relay.target, timeout=30) as c:  # default retries and budget
        items = list(c.localize_stream("tiny", scans(), window=3))
    _answered_once_in_order(items)
    assert len(relay.received) == 3
    lost = [rid for rid in IDS if sum(rid in got for got in relay.received) > 1]
    assert lost, "every break lost an answer in flight, so some scan went twice"
    assert relay.resent_answered == []  # only scans without an answer went again


def test_the_async_client_resumes_the_same_way(relay_of: Any) -> None:
    relay = relay_of([CANCELLED, UNAVAILABLE, CANCELLED], after=1)

    async def main() -> list[Any]:
        async with AsyncClient(relay.target, timeout=30) as c:
            return [it async for it in c.localize_stream("tiny", scans(), window=3)]

    items = asyncio.run(main())
    _answered_once_in_order(items)
    assert len(relay.received) == 4 and relay.resent_answered == []


def test_a_stream_outlives_its_server_killed_and_back_on_its_port_after_2_3_s(relay_of: Any) -> None:
    """The default budget (retry_budget_s, 10 s) spans the restart; the old fixed count of
    three reconnects gave up within about 0.5 s."""
    relay = relay_of()
    items, t_kill = [], 0.0
    with Client(relay.target, timeout=30) as c:
        for it in c.localize_stream("tiny", scans(), window=3):
            items.append(it)
            if len(items) == 3:
                relay.kill()
                t_kill = time.monotonic()
                threading.Timer(2.3, relay.restart).start()
    _answered_once_in_order(items)
    assert len(relay.received) >= 2 and time.monotonic() - t_kill > 2.3


def test_a_stream_its_caller_closes_is_not_resumed(relay_of: Any) -> None:
    relay = relay_of()
    with Client(relay.target, timeout=30) as c:
        first = next(iter(c.localize_stream("tiny", scans(0.2), window=2)))  # then dropped
        assert first.request_id == "s0"
        threading.Timer(0.5, c.close).start()
        t0 = time.monotonic()
        with pytest.raises(SoarError) as info:
            list(c.localize_stream("tiny", scans(0.2), window=2))
    assert info.value.code == CANCELLED and time.monotonic() - t0 < 10
    assert len(relay.received) == 2  # one stream each, neither reopened

    async def main() -> None:
        async with AsyncClient(relay.target, timeout=30) as c:
            with pytest.raises(SoarError) as info:
                async for it in c.localize_stream("tiny", scans(0.2), window=2):
                    if it.request_id == "s1":
                        await c.close()
            assert info.value.code == CANCELLED

    t0 = time.monotonic()
    asyncio.run(main())
    assert time.monotonic() - t0 < 10 and len(relay.received) == 3
