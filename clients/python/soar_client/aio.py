"""The asyncio client (grpc.aio): the same calls as ``Client``, awaitable."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import time
import uuid
from collections import OrderedDict, deque
from collections.abc import AsyncIterable, AsyncIterator, Awaitable, Callable, Iterable, Sequence
from typing import Any, TypeVar

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from soar_client.base import ClientBase
from soar_client.codec import CodecError
from soar_client.errors import BadScanError, SoarError, UnavailableError, from_rpc_error, from_status_number
from soar_client.gravity import gravity_message
from soar_client.link import RETRY_BUDGET_S, Backoff, is_retryable, retry_delay
from soar_client.prepare import prepare_query
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc
from soar_client.results import LocalizeResult, MapInfo, StreamItem, map_from_proto, result_from_proto
from soar_client.stream import ScanInput, split_scan

T = TypeVar("T")


class AsyncClient(ClientBase):
    """``async with AsyncClient(target) as c: await c.localize(map_id, points)``.

    Same deadlines, retries (UNAVAILABLE only, exponential backoff with full jitter),
    keepalive and stream resumption as ``Client``. Query preparation (crop, voxel mean,
    encode) is CPU work and runs in a worker thread so the event loop stays responsive."""

    def __init__(
        self,
        target: str,
        *,
        timeout: float = 5.0,
        retries: int | None = None,
        retry_budget_s: float = RETRY_BUDGET_S,
        token: str | None = None,
        tls: bool = False,
        root_certificates: bytes | None = None,
        keepalive_time_ms: int = 20_000,
        keepalive_timeout_ms: int = 10_000,
        backoff: Backoff | None = None,
        step: float = 0.01,
        options: dict[str, object] | None = None,
    ) -> None:
        self._channel = self._setup(
            target,
            timeout=timeout,
            retries=retries,
            retry_budget_s=retry_budget_s,
            token=token,
            tls=tls,
            root_certificates=root_certificates,
            keepalive_time_ms=keepalive_time_ms,
            keepalive_timeout_ms=keepalive_timeout_ms,
            backoff=backoff,
            step=step,
            options=options,
            insecure_channel=grpc.aio.insecure_channel,
            secure_channel=grpc.aio.secure_channel,
        )
        self._stub = pb_grpc.LocalizationServiceStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)
        self._maps: dict[str, MapInfo] = {}

    async def _call(
        self, fn: Callable[..., Awaitable[T]], request: object, timeout: float | None, map_id: str = ""
    ) -> T:
        deadline = self.timeout if timeout is None else float(timeout)
        metadata = self._routed(map_id)
        started = time.monotonic()
        attempt = 0
        while True:
            try:
                return await fn(request, timeout=deadline, metadata=metadata)
            except grpc.RpcError as err:
                wait = None
                if is_retryable(err.code()):
                    wait = retry_delay(
                        attempt,
                        time.monotonic() - started,
                        retries=self.retries,
                        budget_s=self.retry_budget_s,
                        backoff=self.backoff,
                    )
                if wait is None:
                    raise from_rpc_error(err) from None
                await asyncio.sleep(wait)
                attempt += 1

    async def close(self) -> None:
        await self._channel.close()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def list_maps(self, *, timeout: float | None = None) -> list[MapInfo]:
        resp = await self._call(self._stub.ListMaps, pb.ListMapsRequest(), timeout)
        return [map_from_proto(m) for m in resp.maps]

    async def get_map(self, map_id: str, *, refresh: bool = False, timeout: float | None = None) -> MapInfo:
        if map_id in self._maps and not refresh:
            return self._maps[map_id]
        resp = await self._call(self._stub.GetMap, pb.GetMapRequest(map_id=map_id), timeout, map_id)
        self._maps[map_id] = info = map_from_proto(resp.map)
        return info

    async def health(self, service: str = "", *, timeout: float | None = None) -> str:
        resp = await self._call(self._health.Check, health_pb2.HealthCheckRequest(service=service), timeout)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)

    async def localize(
        self,
        map_id: str,
        points: np.ndarray,
        *,
        encoding: str | None = None,
        bandwidth_kbps: float | None = None,
        prepare: bool = True,
        request_id: str | None = None,
        timeout: float | None = None,
        map_version: str = "",
        gravity: Sequence[float] | None = None,
        roll_pitch_deg: Sequence[float] | None = None,
        gravity_sigma_deg: float = 1.0,
    ) -> LocalizeResult:
        prior = gravity_message(gravity, roll_pitch_deg, gravity_sigma_deg)  # bad input fails here
        info = await self.get_map(map_id, timeout=timeout) if prepare else None
        q = await asyncio.to_thread(
            prepare_query,
            points,
            info,
            encoding=encoding,
            bandwidth_kbps=bandwidth_kbps,
            prepare=prepare,
            step=self.step,
        )
        req = pb.LocalizeRequest(
            map_id=map_id,
            request_id=request_id or uuid.uuid4().hex,
            scan=pb.Scan(payload=q.payload),
            map_version=map_version,
            gravity=prior,
        )
        t0 = time.perf_counter()
        resp = await self._call(self._stub.Localize, req, timeout, map_id)
        latency = (time.perf_counter() - t0) * 1000.0
        return result_from_proto(
            resp.result, bytes_sent=req.ByteSize(), encoding=q.encoding, latency_ms=latency
        )

    async def localize_stream(
        self,
        map_id: str,
        scans: Iterable[ScanInput] | AsyncIterable[ScanInput],
        *,
        encoding: str | None = None,
        bandwidth_kbps: float | None = None,
        prepare: bool = True,
        window: int = 8,
        timeout: float | None = None,
        map_version: str = "",
        gravity: Sequence[float] | None = None,
        roll_pitch_deg: Sequence[float] | None = None,
        gravity_sigma_deg: float = 1.0,
    ) -> AsyncIterator[StreamItem]:
        """As ``Client.localize_stream``: one answer per scan, resumed across link drops."""
        prior = gravity_message(gravity, roll_pitch_deg, gravity_sigma_deg)  # one prior for every scan
        info = await self.get_map(map_id, timeout=timeout) if prepare else None

        def build(rid: str, points: np.ndarray) -> tuple[pb.LocalizeStreamRequest, int]:
            q = prepare_query(
                points,
                info,
                encoding=encoding,
                bandwidth_kbps=bandwidth_kbps,
                prepare=prepare,
                step=self.step,
            )
            req = pb.LocalizeStreamRequest(
                map_id=map_id,
                request_id=rid,
                scan=pb.Scan(payload=q.payload),
                map_version=map_version,
                gravity=prior,
            )
            return req, req.ByteSize()

        stream = _AsyncResumableStream(
            open_call=lambda: self._stub.LocalizeStream(metadata=self._routed(map_id)),
            build=build,
            scans=scans,
            window=window,
            answer_timeout=self.timeout if timeout is None else float(timeout),
            retries=self.stream_retries,
            backoff=self.backoff,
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
    """The asyncio twin of ``stream.ResumableStream``: same bookkeeping, tasks not threads."""

    def __init__(
        self,
        *,
        open_call: Callable[[], Any],
        build: Callable[[str, np.ndarray], tuple[Any, int]],
        scans: Iterable[ScanInput] | AsyncIterable[ScanInput],
        window: int,
        answer_timeout: float,
        retries: int,
        backoff: Backoff,
    ) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self._open_call = open_call
        self._build = build
        self._scans = scans
        self._window = window
        self._answer_timeout = answer_timeout
        self._retries = retries
        self._backoff = backoff
        self._unanswered: OrderedDict[str, tuple[Any, int]] = OrderedDict()
        self._answered: set[str] = set()
        self._outbox: deque[str] = deque()
        self._sent_at: dict[str, float] = {}
        self._feeder_done = False
        self._changed = asyncio.Event()  # something was queued, answered or finished
        self._events: asyncio.Queue[tuple[str, int, Any]] = asyncio.Queue()
        self._attempt = 0
        self._call: Any = None
        self._tasks: list[asyncio.Task] = []

    def _poke(self) -> None:
        self._changed.set()

    async def _wait_change(self) -> None:
        self._changed.clear()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._changed.wait(), 0.05)

    async def _feed(self) -> None:
        counter = itertools.count()
        prefix = uuid.uuid4().hex[:12]
        try:
            async for item in _aiter(self._scans):
                rid, points = split_scan(item, counter, prefix)
                while len(self._unanswered) >= self._window:
                    await self._wait_change()
                if rid in self._unanswered or rid in self._answered:
                    await self._events.put(
                        ("local", -1, StreamItem(rid, error=BadScanError(f"duplicate request_id {rid!r}")))
                    )
                    continue
                try:
                    req, nbytes = await asyncio.to_thread(self._build, rid, points)
                except (CodecError, ValueError, TypeError) as exc:
                    self._answered.add(rid)
                    await self._events.put(("local", -1, StreamItem(rid, error=BadScanError(str(exc)))))
                    continue
                self._unanswered[rid] = (req, nbytes)
                self._outbox.append(rid)
                self._poke()
        except Exception as exc:
            await self._events.put(("fail", -1, exc))
        finally:
            self._feeder_done = True
            self._poke()
            await self._events.put(("wake", -1, None))

    async def _write(self, call: Any, attempt: int) -> None:
        try:
            while attempt == self._attempt:
                if self._outbox:
                    rid = self._outbox.popleft()
                    entry = self._unanswered.get(rid)
                    if entry is None:
                        continue
                    self._sent_at[rid] = time.monotonic()
                    await call.write(entry[0])
                elif self._feeder_done:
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

    def _open(self) -> None:
        self._attempt += 1
        call = self._open_call()
        self._call = call
        self._tasks += [
            asyncio.create_task(self._write(call, self._attempt)),
            asyncio.create_task(self._read(call, self._attempt)),
        ]

    def _reopen(self) -> None:
        self._outbox = deque(self._unanswered.keys())
        self._sent_at.clear()
        if self._call is not None:
            self._call.cancel()
        self._open()

    def _answer(self, resp: Any) -> StreamItem | None:
        rid = resp.request_id
        entry = self._unanswered.pop(rid, None)
        if entry is None:
            return None
        self._answered.add(rid)
        now = time.monotonic()
        latency = (now - self._sent_at.pop(rid, now)) * 1000.0
        self._poke()
        if resp.WhichOneof("outcome") == "error":
            err = from_status_number(resp.error.code, resp.error.message)
            return StreamItem(rid, error=err, bytes_sent=entry[1], latency_ms=latency)
        result = result_from_proto(resp.result, bytes_sent=entry[1], latency_ms=latency)
        return StreamItem(rid, result=result, bytes_sent=entry[1], latency_ms=latency)

    def _finished(self) -> bool:
        return self._feeder_done and not self._unanswered and self._events.empty()

    def _stalled(self) -> bool:
        oldest = min(self._sent_at.values(), default=None)
        return oldest is not None and time.monotonic() - oldest > self._answer_timeout

    async def run(self) -> AsyncIterator[StreamItem]:
        self._tasks.append(asyncio.create_task(self._feed()))
        failures = 0
        try:
            self._open()
            while not self._finished():
                try:
                    kind, attempt, value = await asyncio.wait_for(self._events.get(), 0.05)
                except TimeoutError:
                    kind, attempt, value = "tick", -1, None
                if kind == "resp":
                    item = self._answer(value)
                    if item is not None:
                        failures = 0
                        yield item
                    continue
                if kind == "local":
                    yield value
                    continue
                if kind == "fail":
                    raise value
                broken: SoarError | None = None
                if kind == "end" and attempt == self._attempt:
                    if value is None:
                        if self._finished():
                            break
                        broken = UnavailableError("UNAVAILABLE: stream ended with scans unanswered")
                    elif is_retryable(value.code()):
                        broken = from_rpc_error(value)
                    else:
                        raise from_rpc_error(value)
                elif kind == "tick" and self._stalled():
                    broken = UnavailableError(f"UNAVAILABLE: no answer within {self._answer_timeout:.1f} s")
                if broken is None:
                    continue
                if failures >= self._retries:
                    raise broken
                await asyncio.sleep(self._backoff.delay(failures))
                failures += 1
                self._reopen()
        finally:
            if self._call is not None:
                self._call.cancel()
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
