"""The blocking gRPC client: ``Client(target).localize(map_id, points)``."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar, Unpack

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from soar_client.base import ClientBase
from soar_client.calls import Query, QueryKeywords
from soar_client.errors import PreconditionError
from soar_client.options import ClientOptions
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc
from soar_client.results import LocalizeResult, MapInfo, StreamItem
from soar_client.sensor_image import SensorIntrinsics
from soar_client.stream import ResumableStream, ScanInput

T = TypeVar("T")


class Client(ClientBase):
    """A SOAR client over one gRPC channel; thread-safe, reuse it for every call.

    Every call has a deadline (``timeout`` seconds unless given per call); calls that fail
    with UNAVAILABLE are retried with exponential backoff and full jitter for up to
    ``retry_budget_s`` seconds in all (and at most ``retries`` times when given), long
    enough to ride out a replica restart; localization is idempotent; nothing else is
    retried."""

    def __init__(self, target: str, options: ClientOptions | None = None, /, **overrides: Any) -> None:
        """``overrides`` are ``ClientOptions`` fields (``timeout=3.0, retries=2, ...``)."""
        self._channel = self._setup(
            target,
            options,
            overrides,
            insecure_channel=grpc.insecure_channel,
            secure_channel=grpc.secure_channel,
        )
        self._stub = pb_grpc.LocalizationServiceStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    # ------------------------------------------------------------ plumbing

    def _call(self, fn: Callable[..., T], request: object, timeout: float | None, map_id: str = "") -> T:
        deadline, metadata, retry = self._unary(timeout, map_id, time.monotonic())
        while True:
            try:
                return fn(request, timeout=deadline, metadata=metadata)
            except grpc.RpcError as err:
                time.sleep(self._retry_wait(retry, err, time.monotonic()))

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ maps

    def list_maps(self, *, timeout: float | None = None) -> list[MapInfo]:
        return self._map_list(self._call(self._stub.ListMaps, pb.ListMapsRequest(), timeout))

    def get_map(self, map_id: str, *, refresh: bool = False, timeout: float | None = None) -> MapInfo:
        """The map's description, read once and cached (``refresh`` reads it again)."""
        cached = self._cached_map(map_id, refresh)
        if cached is not None:
            return cached
        resp = self._call(self._stub.GetMap, pb.GetMapRequest(map_id=map_id), timeout, map_id)
        return self._keep_map(map_id, resp)

    def health(self, service: str = "", *, timeout: float | None = None) -> str:
        """ "SERVING", "NOT_SERVING", ... for the server ("") or one map (its id)."""
        resp = self._call(self._health.Check, health_pb2.HealthCheckRequest(service=service), timeout)
        return self._serving_name(resp)

    # ------------------------------------------------------------ localization

    def localize(
        self,
        map_id: str,
        points: np.ndarray,
        *,
        request_id: str | None = None,
        sensor: SensorIntrinsics | None = None,
        ranges: np.ndarray | None = None,
        **kw: Unpack[QueryKeywords],
    ) -> LocalizeResult:
        """Localize one scan ((N, 3) or organized (B, C, 3) float metres, sensor frame).

        ``encoding`` (None: automatic), ``bandwidth_kbps``, ``prepare`` (crop and reduce for
        the map, default True), ``timeout`` and ``map_version`` (pin one) shape the call.
        ``gravity`` is the IMU's down vector in the sensor frame, or give ``roll_pitch_deg``
        (roll, pitch of a Z-Y-X attitude) instead; ``gravity_sigma_deg`` is its 1-sigma.
        Without either the server estimates gravity from the scan (``gravity_source``).
        ``pose_prior`` (x, y, z in the map frame, with ``pose_sigma_m`` and optionally
        ``pose_yaw_deg`` / ``pose_yaw_sigma_deg``) asks the server to track near it (the
        result's ``mode``); ``angular_rate`` (rad/s) and ``velocity`` (m/s) are the sweep's
        motion in the sensor frame, for deskewing.

        ``sensor`` (the LiDAR's ``SensorIntrinsics``, e.g. ``from_ouster(metadata)``) makes an
        organized scan of it go as ``sensor-range`` under the automatic encoding (None or
        ``"auto"``): the intrinsics with this client's first scan of the sensor, its id alone
        after that; ``ranges`` (beams, columns) metres spare measuring them from the points.
        A server that answers that it lacks them (restarted) gets the scan again with them,
        once; ``bytes_sent`` then counts both requests."""
        query = Query.of(map_id, kw)  # bad input fails here
        info = self.get_map(map_id, timeout=query.timeout) if query.prepare else None
        call = self._localize_call(query, points, info, request_id, sensor, ranges)
        req = call.request()
        t0 = time.perf_counter()
        try:
            resp = self._call(self._stub.Localize, req, query.timeout, map_id)
        except PreconditionError as err:
            if not call.resend(err):
                raise
            resp = self._call(self._stub.Localize, call.request(), query.timeout, map_id)
        return call.result(resp, (time.perf_counter() - t0) * 1000.0)

    def localize_stream(
        self, map_id: str, scans: Iterable[ScanInput], *, window: int = 8, **kw: Unpack[QueryKeywords]
    ) -> Iterator[StreamItem]:
        """Stream scans (arrays, or ``(request_id, points)`` pairs) and yield one answer per scan,
        in the order the answers arrive; the keywords are ``localize``'s, one prior for every
        scan. When the link drops, the replica dies or the router resets the stream mid-way,
        a new stream is opened and only the scans without an answer are sent again, for as
        long as ``retry_budget_s`` allows: every scan gets exactly one answer. ``window``
        bounds the scans in flight; ``timeout`` is how long a sent scan may wait for its
        answer before the stream counts as stalled and reconnects."""
        query = Query.of(map_id, kw)  # one prior for every scan; the pose prior with the first only
        info = self.get_map(map_id, timeout=query.timeout) if query.prepare else None
        stream = ResumableStream(
            open_call=lambda requests: self._stub.LocalizeStream(requests, metadata=self._routed(map_id)),
            build=self._stream_requests(query, info),
            scans=scans,
            core=self._stream_core(window, query.timeout),
        )
        yield from stream.run()


__all__ = ["Client"]
