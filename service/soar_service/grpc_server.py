"""The gRPC front end: LocalizationService, AdminService, per-map health and reflection.

`create_grpc_server` builds and binds a server without starting it, so tests bind port 0.
"""

from __future__ import annotations

import functools
import logging
import queue
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from soar_client.proto import admin_pb2, admin_pb2_grpc
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc
from soar_service.auth import check_bearer
from soar_service.errors import ServiceError
from soar_service.executor import AdmissionExecutor
from soar_service.gravity import from_proto as gravity_from_proto
from soar_service.grpc_extras import DecodeAsInvalidArgument, enable_reflection
from soar_service.localizer import Localizer, new_request_id
from soar_service.metrics import ServiceMetrics
from soar_service.registry import MapRegistry, check_map_id
from soar_service.results import LocalizeOutcome
from soar_service.settings import Settings

log = logging.getLogger("soar_service.grpc")

LOCALIZATION_SERVICE = pb.DESCRIPTOR.services_by_name["LocalizationService"].full_name
ADMIN_SERVICE = admin_pb2.DESCRIPTOR.services_by_name["AdminService"].full_name
MAP_HEALTH_PREFIX = "soar.map."
MAPINFO_FIELDS = {f.name for f in pb.MapInfo.DESCRIPTOR.fields}


def map_info(info: dict[str, Any]) -> pb.MapInfo:
    return pb.MapInfo(**{k: v for k, v in info.items() if k in MAPINFO_FIELDS})


def _abort(context: grpc.ServicerContext, err: ServiceError, request_id: str = "") -> None:
    trailing = [("x-request-id", request_id)] if request_id else []
    if err.retry_after_ms is not None:
        trailing.append(("retry-after-ms", str(err.retry_after_ms)))
    if trailing:
        context.set_trailing_metadata(tuple(trailing))
    context.abort(err.grpc_code, err.message)


class LocalizationServicer(pb_grpc.LocalizationServiceServicer):
    def __init__(self, settings: Settings, localizer: Localizer, metrics: ServiceMetrics) -> None:
        self.settings = settings
        self.localizer = localizer
        self.registry = localizer.registry
        self.metrics = metrics

    def _start(self, req: Any, request_id: str, remaining_s: float | None) -> tuple[Future, float]:
        received = time.monotonic()
        deadline_at = self.localizer.deadline_at(remaining_s)
        check_map_id(req.map_id)
        self.registry.require(req.map_id)
        gravity = gravity_from_proto(req)
        t0 = time.monotonic()
        points = self.localizer.decode_payload(req.scan.payload)
        decode_ms = 1000.0 * (time.monotonic() - t0)
        fut = self.localizer.submit(
            req.map_id,
            points,
            request_id=request_id,
            deadline_at=deadline_at,
            version=req.map_version or None,
            decode_ms=decode_ms,
            received_at=received,
            gravity=gravity,
        )
        return fut, deadline_at

    def _record(
        self, transport: str, req: Any, rid: str, code: str, outcome: LocalizeOutcome | None, t0: float
    ):
        latency_ms = 1000.0 * (time.monotonic() - t0)
        self.metrics.observe(transport, req.map_id, code, outcome)
        log.info(
            "localize %s %s",
            req.map_id,
            code,
            extra={
                "request_id": rid,
                "map_id": req.map_id,
                "code": code,
                "latency_ms": round(latency_ms, 2),
                "transport": transport,
            },
        )

    def Localize(self, request: pb.LocalizeRequest, context: grpc.ServicerContext) -> pb.LocalizeResponse:
        t0 = time.monotonic()
        rid = request.request_id or new_request_id()
        code, outcome = "OK", None
        try:
            fut, deadline_at = self._start(request, rid, context.time_remaining())
            context.add_callback(fut.cancel)  # client gone: drop the job if it has not started
            outcome = self.localizer.wait(fut, deadline_at)
            context.set_trailing_metadata((("x-request-id", rid),))
            return pb.LocalizeResponse(result=outcome.to_proto())
        except ServiceError as err:
            code = err.code
            _abort(context, err, rid)
            raise  # not reached: abort raises
        finally:
            self._record("grpc", request, rid, code, outcome, t0)

    def LocalizeStream(
        self, request_iterator: Iterator[pb.LocalizeStreamRequest], context: grpc.ServicerContext
    ) -> Iterator[pb.LocalizeStreamResponse]:
        out: queue.Queue[pb.LocalizeStreamResponse | tuple[str, int]] = queue.Queue()
        slots = threading.Semaphore(self.settings.stream_concurrency)  # bounded work per stream

        def answer(req: Any, rid: str, t0: float, fut: Future | None, err: ServiceError | None) -> None:
            outcome = None
            if fut is not None:
                try:
                    outcome = fut.result()
                except ServiceError as exc:
                    err = exc
                except Exception as exc:  # cancelled or internal: still one answer per request
                    err = ServiceError("INTERNAL", f"internal error: {type(exc).__name__}")
            if outcome is not None:
                out.put(pb.LocalizeStreamResponse(request_id=rid, result=outcome.to_proto()))
                self._record("grpc-stream", req, rid, "OK", outcome, t0)
            else:
                assert err is not None
                error = pb.Error(code=err.grpc_code.value[0], message=err.message)
                out.put(pb.LocalizeStreamResponse(request_id=rid, error=error))
                self._record("grpc-stream", req, rid, err.code, None, t0)
            slots.release()

        def reader() -> None:
            sent = 0
            try:
                for req in request_iterator:
                    slots.acquire()
                    sent += 1
                    t0 = time.monotonic()
                    rid = req.request_id or new_request_id()
                    try:
                        fut, _ = self._start(req, rid, None)
                    except ServiceError as err:
                        answer(req, rid, t0, None, err)
                        continue
                    fut.add_done_callback(functools.partial(answer, req, rid, t0, err=None))
            except Exception as exc:  # the client cancelled or the stream broke
                log.debug("stream reader ended: %s", exc)
            finally:
                out.put(("done", sent))

        threading.Thread(target=reader, name="soar-stream-reader", daemon=True).start()
        answered, total = 0, None
        while total is None or answered < total:
            item = out.get()
            if isinstance(item, tuple):
                total = item[1]
                continue
            answered += 1
            yield item

    def ListMaps(self, request: pb.ListMapsRequest, context: grpc.ServicerContext) -> pb.ListMapsResponse:
        maps = []
        for map_id in self.registry.map_ids():
            try:
                maps.append(map_info(self.registry.info(map_id)))
            except ServiceError:
                continue  # removed while listing
        return pb.ListMapsResponse(maps=maps)

    def GetMap(self, request: pb.GetMapRequest, context: grpc.ServicerContext) -> pb.GetMapResponse:
        try:
            return pb.GetMapResponse(map=map_info(self.registry.info(request.map_id)))
        except ServiceError as err:
            _abort(context, err)
            raise


class AdminServicer(admin_pb2_grpc.AdminServiceServicer):
    def __init__(self, settings: Settings, registry: MapRegistry) -> None:
        self.settings = settings
        self.registry = registry

    def _auth(self, context: grpc.ServicerContext) -> None:
        header = dict(context.invocation_metadata()).get("authorization")
        check_bearer(header, self.settings.admin_token)

    def LoadMap(self, request: admin_pb2.LoadMapRequest, context: grpc.ServicerContext):
        try:
            self._auth(context)
            info = self.registry.load(request.map_id, request.version or None)
            return admin_pb2.LoadMapResponse(map=map_info(info))
        except ServiceError as err:
            _abort(context, err)
            raise

    def UnloadMap(self, request: admin_pb2.UnloadMapRequest, context: grpc.ServicerContext):
        try:
            self._auth(context)
            return admin_pb2.UnloadMapResponse(was_loaded=self.registry.unload(request.map_id))
        except ServiceError as err:
            _abort(context, err)
            raise

    def ReloadMap(self, request: admin_pb2.ReloadMapRequest, context: grpc.ServicerContext):
        try:
            self._auth(context)
            info, swapped, message = self.registry.reload(request.map_id)
            return admin_pb2.ReloadMapResponse(map=map_info(info), swapped=swapped, message=message)
        except ServiceError as err:
            _abort(context, err)
            raise


class HealthReporter:
    """Keeps grpc.health.v1 in step with the registry: "" and the localization service follow
    readiness; "soar.map.<id>" is SERVING while the map is loaded or loadable."""

    def __init__(self, registry: MapRegistry) -> None:
        self.servicer = health.HealthServicer(experimental_non_blocking=True)
        self.registry = registry
        for name in ("", LOCALIZATION_SERVICE):
            self.servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        registry.add_listener(self.on_map)
        threading.Thread(target=self._follow_ready, name="soar-health", daemon=True).start()

    def _follow_ready(self) -> None:
        ok = self.registry.wait_ready()
        status = health_pb2.HealthCheckResponse.SERVING if ok else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", LOCALIZATION_SERVICE):
            self.servicer.set(name, status)

    def on_map(self, map_id: str, state: str) -> None:
        name = MAP_HEALTH_PREFIX + map_id
        if state == "serving":
            self.servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
        elif state == "not_serving":
            self.servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        else:
            self.servicer.set(name, health_pb2.HealthCheckResponse.SERVICE_UNKNOWN)

    def shutdown(self) -> None:
        self.servicer.enter_graceful_shutdown()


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
    ]


def create_grpc_server(
    settings: Settings,
    registry: MapRegistry,
    executor: AdmissionExecutor,
    metrics: ServiceMetrics | None = None,
) -> tuple[grpc.Server, int]:
    """Build and bind (not start) the gRPC server; returns it with the bound port."""
    metrics = metrics or ServiceMetrics(registry)
    # Handler threads only wait on the shared pool; enough of them that admission, not the
    # gRPC thread pool, decides who waits (streams hold a thread each for their lifetime).
    handlers = max(32, 4 * (settings.pool_size + settings.queue_size))
    server = grpc.server(
        ThreadPoolExecutor(max_workers=handlers, thread_name_prefix="soar-grpc"),
        options=grpc_options(settings),
        interceptors=[DecodeAsInvalidArgument()],
    )
    localizer = Localizer(settings, registry, executor)
    pb_grpc.add_LocalizationServiceServicer_to_server(
        LocalizationServicer(settings, localizer, metrics), server
    )
    admin_pb2_grpc.add_AdminServiceServicer_to_server(AdminServicer(settings, registry), server)
    reporter = HealthReporter(registry)
    health_pb2_grpc.add_HealthServicer_to_server(reporter.servicer, server)
    enable_reflection((LOCALIZATION_SERVICE, ADMIN_SERVICE, health.SERVICE_NAME), server)
    port = server.add_insecure_port(f"{settings.host}:{settings.grpc_port}")
    if port == 0:
        raise OSError(f"cannot bind gRPC on {settings.host}:{settings.grpc_port}")
    server.soar_health = reporter  # serve() marks shutdown with it
    return server, port
