"""What the blocking and the asyncio client share: settings, the channel, call metadata,
and every step of a call that is not I/O (its request, what its answer or failure means,
the cached maps and sensor encoders), so the two clients differ only in how they wait."""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import health_pb2

from soar_client.calls import LocalizeCall, PrepareFn, Query, StreamRequests
from soar_client.codec import SensorEncoder
from soar_client.core import Retries, StreamCore
from soar_client.errors import from_rpc_error
from soar_client.link import channel_options, make_credentials
from soar_client.options import ClientOptions
from soar_client.prepare import AUTO, Prepared, prepare_query
from soar_client.proto import localization_pb2 as pb
from soar_client.results import MapInfo, map_from_proto
from soar_client.sensor_image import SensorIntrinsics


class ClientBase:
    """One ``ClientOptions`` and the gRPC channel; ``Client`` and ``AsyncClient`` add the calls."""

    options: ClientOptions
    target: str

    def _setup(
        self,
        target: str,
        options: ClientOptions | None,
        overrides: dict[str, Any],
        *,
        insecure_channel: Callable[..., Any],
        secure_channel: Callable[..., Any],
    ) -> Any:
        """Settle the options and open the channel with the given (sync or aio) factories."""
        self.target = target
        self.options = opts = ClientOptions.of(options, **overrides)
        # One encoder per sensor for the life of this client's channel: the first scan of a
        # sensor carries its intrinsics, later ones its id alone (the server caches them).
        self._sensors: dict[int, SensorEncoder] = {}
        self._sensors_lock = threading.Lock()
        # Map descriptions, read once per map (``get_map(refresh=True)`` reads again).
        self._maps: dict[str, MapInfo] = {}
        self._maps_lock = threading.Lock()
        args = channel_options(opts.keepalive_time_ms, opts.keepalive_timeout_ms, opts.channel_options)
        creds = make_credentials(opts.tls, opts.root_certificates)
        if creds is None:
            return insecure_channel(target, options=args)
        return secure_channel(target, creds, options=args)

    def _deadline(self, timeout: float | None) -> float:
        return self.options.timeout if timeout is None else float(timeout)

    def _preparer(self, query: Query, info: MapInfo | None, ranges: np.ndarray | None = None) -> PrepareFn:
        """How the call's scans are cropped, reduced and encoded for ``info``'s map with this
        client's step (given a sensor encoder, or None)."""

        def prepare(points: Any, sensor: SensorEncoder | None, scan_ranges: np.ndarray | None) -> Prepared:
            return prepare_query(
                points,
                info,
                encoding=query.encoding,
                bandwidth_kbps=query.bandwidth_kbps,
                prepare=query.prepare,
                step=self.options.step,
                sensor=sensor,
                ranges=ranges if scan_ranges is None else scan_ranges,
            )

        return prepare

    def _localize_call(
        self,
        query: Query,
        points: np.ndarray,
        info: MapInfo | None,
        request_id: str | None,
        sensor: SensorIntrinsics | None,
        ranges: np.ndarray | None,
    ) -> LocalizeCall:
        """One unary localization of ``points`` (with this client's encoder for ``sensor``)."""
        enc = self._sensor_encoder(sensor, points, query.encoding)
        rid = request_id or uuid.uuid4().hex
        return LocalizeCall(query, points, rid, self._preparer(query, info, ranges), enc)

    def _stream_requests(self, query: Query, info: MapInfo | None) -> StreamRequests:
        return StreamRequests(query, self._preparer(query, info))

    def _sensor_encoder(
        self, sensor: SensorIntrinsics | None, points: np.ndarray, encoding: str | None
    ) -> SensorEncoder | None:
        """This client's encoder for ``sensor`` when the scan is to go as ``sensor-range``:
        asked for, or left to the automatic choice and organized as the sensor's image (any
        other scan of that sensor, e.g. one already cut to (N, 3), goes as a cloud)."""
        if sensor is None or encoding not in (None, AUTO, "sensor-range"):
            return None
        shape = np.shape(points)
        if encoding != "sensor-range" and shape != (sensor.beams, sensor.columns, 3):
            return None
        with self._sensors_lock:
            enc = self._sensors.get(sensor.sensor_id)
            if enc is None:
                self._sensors[sensor.sensor_id] = enc = SensorEncoder(sensor)
            return enc

    # ---- the unary calls' non-I/O halves -----------------------------------------------

    def _unary(self, timeout: float | None, map_id: str, now: float) -> tuple[float, Any, Retries]:
        """A unary call's deadline, metadata and retry books, the call starting at ``now``."""
        return self._deadline(timeout), self._routed(map_id), Retries(self.options, now)

    @staticmethod
    def _retry_wait(retry: Retries, err: grpc.RpcError, now: float) -> float:
        """Seconds to wait before trying a failed call again; its SoarError is raised when it
        is not to be retried (not UNAVAILABLE, or the retries or their budget spent)."""
        wait = retry.after(err.code(), now)
        if wait is None:
            raise from_rpc_error(err) from None
        return wait

    def _cached_map(self, map_id: str, refresh: bool) -> MapInfo | None:
        if refresh:
            return None
        with self._maps_lock:
            return self._maps.get(map_id)

    def _keep_map(self, map_id: str, resp: pb.GetMapResponse) -> MapInfo:
        info = map_from_proto(resp.map)
        with self._maps_lock:
            self._maps[map_id] = info
        return info

    @staticmethod
    def _map_list(resp: pb.ListMapsResponse) -> list[MapInfo]:
        return [map_from_proto(m) for m in resp.maps]

    @staticmethod
    def _serving_name(resp: health_pb2.HealthCheckResponse) -> str:
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)

    def _routed(self, map_id: str) -> tuple[tuple[str, str], ...]:
        """Call metadata; ``x-soar-map-id`` lets a load balancer route gRPC by map (deploy/haproxy.cfg)."""
        metadata = self.options.metadata
        return (*metadata, ("x-soar-map-id", map_id)) if map_id else metadata

    def _stream_core(self, window: int, timeout: float | None) -> StreamCore:
        """The books of one resumable stream: ``timeout`` is how long a scan waits for its answer."""
        return StreamCore(self.options, window=window, answer_timeout=self._deadline(timeout))
