"""The asyncio client (grpc.aio): the same calls as ``Client``, awaitable."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import time
import uuid
from collections.abc import AsyncIterable, AsyncIterator, Awaitable, Callable, Iterable
from typing import Any, TypeVar, Unpack

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from soar_client.base import ClientBase
from soar_client.calls import Query, QueryKeywords
from soar_client.codec import CodecError
from soar_client.core import Fail, Reconnect, StreamCore
from soar_client.errors import PreconditionError
from soar_client.options import ClientOptions
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc
from soar_client.results import LocalizeResult, MapInfo, StreamItem
from soar_client.sensor_image import SensorIntrinsics
from soar_client.stream import ScanInput, split_scan

_POLL_S = 0.05

T = TypeVar("T")


class AsyncClient(ClientBase):
    """``async with AsyncClient(target) as c: await c.localize(map_id, points)``.

    Same deadlines, retries (UNAVAILABLE only, exponential backoff with full jitter),
    keepalive and stream resumption as ``Client``. Query preparation (crop, voxel mean,
    encode) is CPU work and runs in a worker thread so the event loop stays responsive."""

    def __init__(self, target: str, options: ClientOptions | None = None, /, **overrides: Any) -> None:
        """``overrides`` are ``ClientOptions`` fields (``timeout=3.0, retries=2, ...``)."""
        self._channel = self._setup(
            target,
            options,
            overrides,
            insecure_channel=grpc.aio.insecure_channel,
            secure_channel=grpc.aio.secure_channel,
        )
        self._stub = pb_grpc.LocalizationServiceStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    async def _call(
        self, fn: Callable[..., Awaitable[T]], request: object, timeout: float | None, map_id: str = ""
    ) -> T:
        deadline, metadata, retry = self._unary(timeout, map_id, time.monotonic())
        while True:
            try:
                return await fn(request, timeout=deadline, metadata=metadata)
            except grpc.RpcError as err:
                await asyncio.sleep(self._retry_wait(retry, err, time.monotonic()))

    async def close(self) -> None:
        await self._channel.close()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def list_maps(self, *, timeout: float | None = None) -> list[MapInfo]:
        return self._map_list(await self._call(self._stub.ListMaps, pb.ListMapsRequest(), timeout))

    async def get_map(self, map_id: str, *, refresh: bool = False, timeout: float | None = None) -> MapInfo:
        cached = self._cached_map(map_id, refresh)
        if cached is not None:
            return cached
        resp = await self._call(self._stub.GetMap, pb.GetMapRequest(map_id=map_id), timeout, map_id)
        return self._keep_map(map_id, resp)

    async def health(self, service: str = "", *, timeout: float | None = None) -> str:
        resp = await self._call(self._health.Check, health_pb2.HealthCheckRequest(service=service), timeout)
        return self._serving_name(resp)

    async def localize(
        self,
        map_id: str,
        points: np.ndarray,
        *,
        request_id: str | None = None,
        sensor: SensorIntrinsics | None = None,
        ranges: np.ndarray | None = None,
        **kw: Unpack[QueryKeywords],
    ) -> LocalizeResult:
        """As ``Client.localize``; preparing the scan runs in a worker thread."""
        query = Query.of(map_id, kw)  # bad input fails here
        info = await self.get_map(map_id, timeout=query.timeout) if query.prepare else None
        call = self._localize_call(query, points, info, request_id, sensor, ranges)
        req = await asyncio.to_thread(call.request)
        t0 = time.perf_counter()
        try:
            resp = await self._call(self._stub.Localize, req, query.timeout, map_id)
        except PreconditionError as err:
            if not call.resend(err):
                raise
            req = await asyncio.to_thread(call.request)
            resp = await self._call(self._stub.Localize, req, query.timeout, map_id)
        return call.result(resp, (time.perf_counter() - t0) * 1000.0)

    async def localize_stream(
        self,
        map_id: str,
        scans: Iterable[ScanInput] | AsyncIterable[ScanInput],
        *,
        window: int = 8,
        **kw: Unpack[QueryKeywords],
    ) -> AsyncIterator[StreamItem]:
        """As ``Client.localize_stream``: one answer per scan, resumed across link drops."""
        query = Query.of(map_id, kw)  # one prior for every scan; the pose prior with the first only
        info = await self.get_map(map_id, timeout=query.timeout) if query.prepare else None
        stream = _AsyncResumableStream(
            open_call=lambda: self._stub.LocalizeStream(metadata=self._routed(map_id)),
            build=self._stream_requests(query, info),
            scans=scans,
            core=self._stream_core(window, query.timeout),
        )
        async for item in stream.run():
            yield item


async def _aiter(scans: Iterable[ScanInput] | AsyncIterable[ScanInput]) -> AsyncIterator[ScanInput]:
    if isinstance(scans, AsyncIterable):
        async for s in scans:
            yield s
    else:
        for s in scans:
            yield s


class _AsyncResumableStream:
    """The asyncio driver of ``core.StreamCore``: the same decisions as
    ``stream.ResumableStream``, tasks instead of threads."""

    def __init__(
        self,
        *,
        open_call: Callable[[], Any],
        build: Callable[[str, np.ndarray], tuple[Any, int]],
        scans: Iterable[ScanInput] | AsyncIterable[ScanInput],
        core: StreamCore,
    ) -> None:
        self._open_call = open_call
        self._build = build
        self._scans = scans
        self._core = core
        self._changed = asyncio.Event()  # something was queued, answered or finished
        self._events: asyncio.Queue[tuple[str, int, Any]] = asyncio.Queue()
        self._call: Any = None
        self._tasks: list[asyncio.Task[None]] = []

    def _poke(self) -> None:
        self._changed.set()

    async def _wait_change(self) -> None:
        self._changed.clear()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._changed.wait(), _POLL_S)

    async def _feed(self) -> None:
        counter = itertools.count()
        prefix = uuid.uuid4().hex[:12]
        core = self._core
        try:
            async for item in _aiter(self._scans):
                rid, points = split_scan(item, counter, prefix)
                while not core.has_room():
                    await self._wait_change()
                if not core.admit(rid):
                    await self._events.put(("wake", -1, None))
                    continue
                try:
                    req, nbytes = await asyncio.to_thread(self._build, rid, points)
                except (CodecError, ValueError, TypeError) as exc:
                    core.refuse(rid, str(exc))
                    await self._events.put(("wake", -1, None))
                    continue
                core.queue(rid, req, nbytes)
                self._poke()
        except Exception as exc:
            await self._events.put(("fail", -1, exc))
        finally:
            core.end_input()
            self._poke()
            await self._events.put(("wake", -1, None))

    async def _write(self, call: Any, attempt: int) -> None:
        core = self._core
        try:
            while attempt == core.attempt:
                req = core.next_request(time.monotonic())
                if req is not None:
                    await call.write(req)
                elif core.writing_done():
                    await call.done_writing()
                    return
                else:
                    await self._wait_change()
        except (grpc.RpcError, asyncio.InvalidStateError):
            return  # the read side reports the stream's end

    async def _read(self, call: Any, attempt: int) -> None:
        try:
            while True:
                resp = await call.read()
                if resp is grpc.aio.EOF:
                    break
                await self._events.put(("resp", attempt, resp))
            await self._events.put(("end", attempt, None))
        except grpc.RpcError as err:
            await self._events.put(("end", attempt, err))
        except asyncio.CancelledError:
            # grpc.aio's word for a call cancelled in this process: by the caller closing
            # the channel (never resumed), by _open replacing it, or this task cancelled.
            self._events.put_nowait(("cancelled", attempt, None))
            raise

    def _open(self) -> None:
        """Drop the current stream (if any) and open the next; unanswered scans go first."""
        attempt = self._core.reopen()
        if self._call is not None:
            self._call.cancel()
        self._call = call = self._open_call()
        self._tasks += [
            asyncio.create_task(self._write(call, attempt)),
            asyncio.create_task(self._read(call, attempt)),
        ]

    async def run(self) -> AsyncIterator[StreamItem]:
        self._tasks.append(asyncio.create_task(self._feed()))
        core = self._core
        try:
            self._open()
            while not core.finished():
                local = core.take_local()
                if local is not None:
                    yield local
                    continue
                try:
                    kind, attempt, value = await asyncio.wait_for(self._events.get(), _POLL_S)
                except TimeoutError:
                    kind, attempt, value = "tick", -1, None
                if kind == "fail":
                    raise value
                item, action = core.event(kind, attempt, value, time.monotonic())
                if kind == "resp":
                    self._poke()  # room for the feeder
                if item is not None:
                    yield item
                if isinstance(action, Fail):
                    raise action.error
                if isinstance(action, Reconnect):
                    await asyncio.sleep(action.delay_s)
                    self._open()
        finally:
            if self._call is not None:
                self._call.cancel()
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
