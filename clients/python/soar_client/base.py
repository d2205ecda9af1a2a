"""What the blocking and the asyncio client share: settings, call metadata, the channel."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from soar_client.codec import SensorEncoder
from soar_client.core import StreamCore
from soar_client.errors import PreconditionError
from soar_client.link import channel_options, make_credentials
from soar_client.options import ClientOptions
from soar_client.prepare import AUTO, Prepared, prepare_query
from soar_client.proto import localization_pb2 as pb
from soar_client.results import MapInfo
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
        args = channel_options(opts.keepalive_time_ms, opts.keepalive_timeout_ms, opts.channel_options)
        creds = make_credentials(opts.tls, opts.root_certificates)
        if creds is None:
            return insecure_channel(target, options=args)
        return secure_channel(target, creds, options=args)

    def _deadline(self, timeout: float | None) -> float:
        return self.options.timeout if timeout is None else float(timeout)

    def _prepare(
        self,
        points: np.ndarray,
        info: MapInfo | None,
        encoding: str | None,
        bandwidth_kbps: float | None,
        prepare: bool,
        sensor: SensorEncoder | None = None,
        ranges: np.ndarray | None = None,
    ) -> Prepared:
        """One scan cropped, reduced and encoded for ``info``'s map with this client's step."""
        return prepare_query(
            points,
            info,
            encoding=encoding,
            bandwidth_kbps=bandwidth_kbps,
            prepare=prepare,
            step=self.options.step,
            sensor=sensor,
            ranges=ranges,
        )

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

    @staticmethod
    def _resend_intrinsics(err: PreconditionError, sent: Prepared, sensor: SensorEncoder | None) -> bool:
        """Whether a refused scan is the server asking for the intrinsics it lost (restarted,
        or its cache moved on): then the encoder forgets that it sent them, so the next
        payload carries them. Only a scan that went with the id alone is worth resending."""
        if sensor is None or sent.encoding != "sensor-range" or sent.with_intrinsics:
            return False
        if not err.unknown_sensor:
            return False
        sensor.forget()
        return True

    @staticmethod
    def _localize_request(
        map_id: str, request_id: str, q: Prepared, map_version: str, gravity: Any, near: Any, motion: Any
    ) -> pb.LocalizeRequest:
        """The unary request for one prepared scan and its priors (messages or None)."""
        return pb.LocalizeRequest(
            map_id=map_id,
            request_id=request_id,
            scan=pb.Scan(payload=q.payload),
            map_version=map_version,
            gravity=gravity,
            pose_prior=near,
            motion=motion,
        )

    def _routed(self, map_id: str) -> tuple[tuple[str, str], ...]:
        """Call metadata; ``x-soar-map-id`` lets a load balancer route gRPC by map (deploy/haproxy.cfg)."""
        metadata = self.options.metadata
        return (*metadata, ("x-soar-map-id", map_id)) if map_id else metadata

    def _stream_core(self, window: int, timeout: float | None) -> StreamCore:
        """The books of one resumable stream: ``timeout`` is how long a scan waits for its answer."""
        return StreamCore(
            window=window,
            answer_timeout=self._deadline(timeout),
            retries=self.options.stream_retries,
            backoff=self.options.backoff,
        )
