"""The gRPC front end on grpc.aio: LocalizationService, AdminService, per-map health, reflection.

Every call is a coroutine on one event loop (its own thread, `GrpcRunner`), so an open
LocalizeStream that sends nothing costs memory, not a thread: a fleet's idle streams never
starve Health/Check or ListMaps. CPU work never runs on the loop: decoding and checking a
scan go to a small decode pool, the map's work to the bounded AdmissionExecutor (whose
refusals stay immediate), blocking registry calls to the loop's default executor.
`create_grpc_server` builds and binds a server (inside a running loop) without starting it,
so tests bind port 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import AsyncGenerator, AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer as AsyncHealthServicer

from soar_client.proto import admin_pb2, admin_pb2_grpc
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc
from soar_client.results import LocalizeResult
from soar_service.auth import check_bearer
from soar_service.errors import ServiceError
from soar_service.grpc_extras import StatusInterceptor, enable_reflection
from soar_service.localizer import Call, Localizer, Scan, elapsed_ms, new_request_id
from soar_service.registry import MapRegistry
from soar_service.settings import Settings
from soar_service.stream_limits import InFlight, StreamLimits
from soar_service.stream_track import StreamTrack
from soar_service.wire.priors import Priors

log = logging.getLogger("soar_service.grpc")

LOCALIZATION_SERVICE = pb.DESCRIPTOR.services_by_name["LocalizationService"].full_name
ADMIN_SERVICE = admin_pb2.DESCRIPTOR.services_by_name["AdminService"].full_name
MAP_HEALTH_PREFIX = "soar.map."
MAPINFO_FIELDS = {f.name for f in pb.MapInfo.DESCRIPTOR.fields}
T = TypeVar("T")


def map_info(info: dict[str, Any]) -> pb.MapInfo:
    return pb.MapInfo(**{k: v for k, v in info.items() if k in MAPINFO_FIELDS and v is not None})


def client_host(host: str) -> str:
    """The address a client on this machine reaches a server listening on ``host`` at."""
    return {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(host, host)


def _remaining(context: grpc.aio.ServicerContext) -> float | None:
    try:
        return context.time_remaining()
    except Exception:  # no deadline on some transports
        return None


class LocalizationServicer(pb_grpc.LocalizationServiceServicer):
    def __init__(
        self,
        settings: Settings,
        localizer: Localizer,
        decode_pool: ThreadPoolExecutor,
        streams: StreamLimits,
        inflight: InFlight,
    ) -> None:
        self.settings = settings
        self.localizer = localizer
        self.registry = localizer.registry
        self.decode_pool = decode_pool
        self.streams = streams
        self.inflight = inflight

    async def _off_loop(self, fn: Callable[..., T], *args: Any) -> T:
        return await asyncio.get_running_loop().run_in_executor(self.decode_pool, fn, *args)

    def _read(self, req: Any) -> Scan:
        """A request's priors, then its decoded scan (in the decode pool)."""
        priors = Priors.from_proto(req)
        t0 = time.monotonic()
        points, times = self.localizer.decode_timed(req.scan.payload, req.scan.content_type)
        return Scan(points, times, priors, elapsed_ms(t0))

    async def _localize(self, req: Any, call: Call) -> LocalizeResult:
        return await self.localizer.localize(call, lambda: self._off_loop(self._read, req))

    async def Localize(
        self, request: pb.LocalizeRequest, context: grpc.aio.ServicerContext
    ) -> pb.LocalizeResponse:
        rid = request.request_id or new_request_id()
        context.set_trailing_metadata((("x-request-id", rid),))  # answers and errors (StatusInterceptor)
        with self.inflight:
            call = Call("grpc", request.map_id, rid, request.map_version, _remaining(context))
            outcome = await self._localize(request, call)
        return pb.LocalizeResponse(result=outcome.to_proto())

    async def LocalizeStream(
        self, request_iterator: AsyncIterator[pb.LocalizeStreamRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.LocalizeStreamResponse]:
        held = self._hold_stream(context)
        try:
            session = _StreamSession(self, self._stream_track(), self.settings.stream_concurrency)
            # aclosing: a client that goes away ends the session's reader and tasks now, not
            # whenever the abandoned generator is collected.
            async with contextlib.aclosing(session.run(request_iterator)) as answers:
                async for resp in answers:
                    yield resp
        finally:
            held.close()

    def _hold_stream(self, context: grpc.aio.ServicerContext) -> contextlib.ExitStack:
        """This stream's slot and its place among calls in flight (RESOURCE_EXHAUSTED: refused)."""
        held = contextlib.ExitStack()
        held.enter_context(self.streams.open(context.peer()))
        held.enter_context(self.inflight)
        return held

    def _stream_track(self) -> StreamTrack:
        """A stream's own track: its fixes become the pose prior of its next scans."""
        s = self.settings
        return StreamTrack(
            speed_mps=s.track_speed_mps,
            base_sigma_m=s.track_sigma_m,
            yaw_rate_dps=s.track_yaw_rate_dps,
            max_age_s=s.track_max_age_s,
        )

    async def _stream_answer(self, req: Any, track: StreamTrack) -> pb.LocalizeStreamResponse:
        """One stream request's answer: its result, or its error inline (the stream goes on)."""
        rid = req.request_id or new_request_id()
        try:
            call = Call("grpc-stream", req.map_id, rid, req.map_version, None, track)
            outcome = await self._localize(req, call)
            return pb.LocalizeStreamResponse(request_id=rid, result=outcome.to_proto())
        except ServiceError as err:
            return _stream_error(rid, err.grpc_code, err.message)
        except Exception as exc:  # internal: still one answer per request
            log.exception("stream request failed")
            return _stream_error(rid, grpc.StatusCode.INTERNAL, f"internal error: {type(exc).__name__}")

    async def ListMaps(
        self, request: pb.ListMapsRequest, context: grpc.aio.ServicerContext
    ) -> pb.ListMapsResponse:
        infos = await asyncio.to_thread(self.registry.infos)
        return pb.ListMapsResponse(maps=[map_info(info) for info in infos])

    async def GetMap(self, request: pb.GetMapRequest, context: grpc.aio.ServicerContext) -> pb.GetMapResponse:
        info = await asyncio.to_thread(self.registry.info, request.map_id)
        return pb.GetMapResponse(map=map_info(info))


def _stream_error(rid: str, code: grpc.StatusCode, message: str) -> pb.LocalizeStreamResponse:
    return pb.LocalizeStreamResponse(request_id=rid, error=pb.Error(code=code.value[0], message=message))


class _StreamSession:
    """The books of one open LocalizeStream: requests are answered concurrently (at most
    ``concurrency`` at a time, so one stream cannot take every worker) and each answer is
    yielded as it comes; the stream ends once every request the client sent is answered."""

    def __init__(self, servicer: LocalizationServicer, track: StreamTrack, concurrency: int) -> None:
        self.servicer = servicer
        self.track = track
        # Answers, and once the client's side ends, the number of requests it sent.
        self.out: asyncio.Queue[pb.LocalizeStreamResponse | int] = asyncio.Queue()
        self.slots = asyncio.Semaphore(concurrency)  # bounded work per stream
        self.tasks: set[asyncio.Task] = set()
        self.failure: list[BaseException] = []

    async def _answer(self, req: Any) -> None:
        try:
            resp = await self.servicer._stream_answer(req, self.track)
        finally:
            self.slots.release()
        self.out.put_nowait(resp)

    async def _read(self, request_iterator: AsyncIterator[Any]) -> None:
        sent = 0
        try:
            async for req in request_iterator:
                await self.slots.acquire()
                sent += 1
                task = asyncio.create_task(self._answer(req))
                self.tasks.add(task)
                task.add_done_callback(self.tasks.discard)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # an abort (unparsable message) or a broken stream
            self.failure.append(exc)
        self.out.put_nowait(sent)

    async def run(
        self, request_iterator: AsyncIterator[Any]
    ) -> AsyncGenerator[pb.LocalizeStreamResponse, None]:
        """Every answer of the stream, as each comes; an unparsable request ends it (abort)."""
        read = asyncio.create_task(self._read(request_iterator))
        answered, total = 0, None
        try:
            while total is None or answered < total:
                item = await self.out.get()
                if isinstance(item, int):
                    total = item
                    continue
                answered += 1
                yield item
            if self.failure and isinstance(self.failure[0], grpc.aio.AbortError):
                raise self.failure[0]
        finally:
            read.cancel()
            for task in list(self.tasks):
                task.cancel()


class AdminServicer(admin_pb2_grpc.AdminServiceServicer):
    def __init__(self, settings: Settings, registry: MapRegistry) -> None:
        self.settings = settings
        self.registry = registry

    async def _call(self, context: grpc.aio.ServicerContext, fn: Callable[[], T]) -> T:
        """``fn`` off the loop, for a call that carries the admin token (else UNAUTHENTICATED)."""
        header = dict(context.invocation_metadata() or ()).get("authorization")
        check_bearer(header, self.settings.admin_token)
        return await asyncio.to_thread(fn)  # loading a map takes seconds: off the loop

    async def LoadMap(self, request: admin_pb2.LoadMapRequest, context: grpc.aio.ServicerContext):
        info = await self._call(context, lambda: self.registry.load(request.map_id, request.version or None))
        return admin_pb2.LoadMapResponse(map=map_info(info))

    async def UnloadMap(self, request: admin_pb2.UnloadMapRequest, context: grpc.aio.ServicerContext):
        was = await self._call(context, lambda: self.registry.unload(request.map_id))
        return admin_pb2.UnloadMapResponse(was_loaded=was)

    async def ReloadMap(self, request: admin_pb2.ReloadMapRequest, context: grpc.aio.ServicerContext):
        info, swapped, message = await self._call(context, lambda: self.registry.reload(request.map_id))
        return admin_pb2.ReloadMapResponse(map=map_info(info), swapped=swapped, message=message)


class HealthReporter:
    """Keeps grpc.health.v1 in step with the registry: "" and the localization service follow
    readiness; "soar.map.<id>" is SERVING while the map is loaded or loadable.

    The registry reports from its own threads; the asyncio health servicer lives on the
    server's loop, so every change is handed to that loop."""

    def __init__(self, registry: MapRegistry, loop: asyncio.AbstractEventLoop) -> None:
        self.servicer = AsyncHealthServicer()
        self.registry = registry
        self.loop = loop
        for name in ("", LOCALIZATION_SERVICE):
            self._set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        registry.add_listener(self.on_map)
        threading.Thread(target=self._follow_ready, name="soar-health", daemon=True).start()

    def _set(self, name: str, status: int) -> None:
        if self.loop.is_closed():
            return
        asyncio.run_coroutine_threadsafe(self.servicer.set(name, status), self.loop)

    def _follow_ready(self) -> None:
        ok = self.registry.wait_ready()
        status = health_pb2.HealthCheckResponse.SERVING if ok else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", LOCALIZATION_SERVICE):
            self._set(name, status)

    def on_map(self, map_id: str, state: str) -> None:
        name = MAP_HEALTH_PREFIX + map_id
        if state == "serving":
            self._set(name, health_pb2.HealthCheckResponse.SERVING)
        elif state == "not_serving":
            self._set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        else:
            self._set(name, health_pb2.HealthCheckResponse.SERVICE_UNKNOWN)

    def shutdown(self) -> None:
        """NOT_SERVING everywhere, now (callable from any thread)."""
        if self.loop.is_closed():
            return
        asyncio.run_coroutine_threadsafe(self.servicer.enter_graceful_shutdown(), self.loop).result(5)


def grpc_options(settings: Settings) -> list[tuple[str, int]]:
    limit = settings.max_message_bytes
    return [
        ("grpc.max_receive_message_length", limit),
        ("grpc.max_send_message_length", limit),
        # Drones ping every 20 s through NATs; never answer them with too_many_pings.
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
        ("grpc.http2.max_ping_strikes", 0),
        ("grpc.so_reuseport", 0),  # a second server on a taken port must fail, not share it
        # HTTP/2 lets a connection open this many streams; the service's own per-connection
        # limit (a clear RESOURCE_EXHAUSTED) sits below it, with room for unary calls.
        ("grpc.max_concurrent_streams", settings.max_streams_per_connection + 100),
    ]


def create_grpc_server(localizer: Localizer) -> tuple[grpc.aio.Server, int]:
    """Build and bind (not start) the asyncio gRPC server over the service's one Localizer (REST
    shares it); call it on the loop that will run it."""
    loop = asyncio.get_running_loop()
    settings, registry, metrics = localizer.settings, localizer.registry, localizer.metrics
    server = grpc.aio.server(options=grpc_options(settings), interceptors=[StatusInterceptor()])
    decode_pool = ThreadPoolExecutor(max_workers=settings.decode_threads, thread_name_prefix="soar-decode")
    streams = StreamLimits(settings.max_streams, settings.max_streams_per_connection)
    inflight = InFlight()
    servicer = LocalizationServicer(settings, localizer, decode_pool, streams, inflight)
    pb_grpc.add_LocalizationServiceServicer_to_server(servicer, server)
    admin_pb2_grpc.add_AdminServiceServicer_to_server(AdminServicer(settings, registry), server)
    reporter = HealthReporter(registry, loop)
    health_pb2_grpc.add_HealthServicer_to_server(reporter.servicer, server)
    enable_reflection((LOCALIZATION_SERVICE, ADMIN_SERVICE, health.SERVICE_NAME), server)
    port = server.add_insecure_port(f"{settings.host}:{settings.grpc_port}")
    if port == 0:
        raise OSError(f"cannot bind gRPC on {settings.host}:{settings.grpc_port}")
    server.soar_health = reporter  # stop() marks shutdown with it
    server.soar_streams = streams
    server.soar_inflight = inflight
    server.soar_decode_pool = decode_pool
    metrics.track_streams(streams)
    return server, port


class GrpcRunner:
    """The asyncio gRPC server on its own event loop thread, driven from synchronous code."""

    def __init__(self, localizer: Localizer) -> None:
        self.localizer = localizer
        self.loop = asyncio.new_event_loop()
        self._stopped = asyncio.Event()
        self.server: grpc.aio.Server | None = None
        self.port: int | None = None
        self._thread: threading.Thread | None = None

    @property
    def streams(self) -> StreamLimits:
        return self.server.soar_streams  # type: ignore[union-attr]

    def start(self) -> int:
        started: threading.Event = threading.Event()
        failure: list[BaseException] = []

        async def main() -> None:
            try:
                self.server, self.port = create_grpc_server(self.localizer)
                await self.server.start()
                await self._settle()
            except BaseException as exc:
                failure.append(exc)
                started.set()
                return
            started.set()
            await self._stopped.wait()

        def run() -> None:
            asyncio.set_event_loop(self.loop)
            try:
                self.loop.run_until_complete(main())
            finally:
                self.loop.run_until_complete(self.loop.shutdown_default_executor())
                self.loop.close()

        self._thread = threading.Thread(target=run, name="soar-grpc-loop", daemon=True)
        self._thread.start()
        if not started.wait(30):
            raise RuntimeError("gRPC server did not start")
        if failure:
            self._thread.join(5)
            raise failure[0]
        assert self.port is not None
        return self.port

    async def _settle(self) -> None:
        """One call to the server itself before start() returns. A grpc.aio server stopped
        before it has served anything can wait forever for its shutdown to complete (seen
        with grpcio 1.86 when a test stops it right after starting it); after one call it
        stops at once."""
        host = client_host(self.localizer.settings.host)
        target = f"[{host}]:{self.port}" if ":" in host else f"{host}:{self.port}"
        async with grpc.aio.insecure_channel(target) as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            await stub.Check(health_pb2.HealthCheckRequest(service=LOCALIZATION_SERVICE), timeout=10)

    def mark_shutdown(self) -> None:
        if self.server is not None:
            self.server.soar_health.shutdown()

    async def _shutdown(self, grace: float) -> None:
        """server.stop(grace), then end the loop's main coroutine.

        grpc.aio (1.86) stopped shortly after its first calls can miss the notice that its
        shutdown completed and wait forever, though it has stopped accepting at once. So the
        stop is awaited while calls of this server are still in flight (at most `grace`),
        and half a second more once none are; past that the loop ends anyway."""
        assert self.server is not None
        inflight: InFlight = self.server.soar_inflight
        stop = asyncio.ensure_future(self.server.stop(grace))
        deadline = time.monotonic() + grace
        idle_since: float | None = None
        while not stop.done():
            now = time.monotonic()
            if inflight.calls > 0 and now < deadline:
                idle_since = None
            else:
                idle_since = idle_since or now
                if now - idle_since > 0.5:
                    log.warning("gRPC server stopped accepting; not waiting for its shutdown notice")
                    break
            await asyncio.sleep(0.02)
        self._stopped.set()

    def stop(self, grace: float) -> None:
        """Stop accepting, give calls in flight `grace` seconds, then end the loop's thread."""
        if self.server is None or self._thread is None or self.loop.is_closed():
            return
        fut = asyncio.run_coroutine_threadsafe(self._shutdown(grace), self.loop)
        try:
            fut.result(grace + 5)
        except Exception:
            log.exception("gRPC server stop failed")
        self._thread.join(5)
        self.server.soar_decode_pool.shutdown(wait=False)
