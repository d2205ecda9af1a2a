"""What a localization call is, without I/O: the part the blocking and the asyncio client
share (as ``core`` is for streams and retries). ``Query`` holds a call's options (the
``QueryKeywords`` every localize method takes) and its priors as messages; ``LocalizeCall``
makes a unary call's request, says whether a refusal is to be answered by sending it again
(a server that lost a sensor's intrinsics) and turns the answer into a ``LocalizeResult``;
``StreamRequests`` builds a stream's requests. The clients' methods only send, await and
sleep around them."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypedDict

import numpy as np

from soar_client.codec import SensorEncoder
from soar_client.errors import PreconditionError
from soar_client.gravity import gravity_message
from soar_client.prepare import Prepared
from soar_client.priors import motion_message, pose_prior_message
from soar_client.proto import localization_pb2 as pb
from soar_client.results import LocalizeResult, result_from_proto
from soar_client.stream import SensorScan, scan_gravity

# One scan cropped, reduced and encoded for its map, with the given sensor encoder (or None).
PrepareFn = Callable[[Any, SensorEncoder | None, np.ndarray | None], Prepared]  # points, sensor, ranges


class QueryKeywords(TypedDict, total=False):
    """The keywords that ``localize`` and ``localize_stream`` share, blocking and asyncio
    alike (``Client.localize`` says what each means): written once, not four times."""

    encoding: str | None
    bandwidth_kbps: float | None
    prepare: bool  # default True
    timeout: float | None
    map_version: str
    gravity: Sequence[float] | None
    roll_pitch_deg: Sequence[float] | None
    gravity_sigma_deg: float  # default 1.0
    pose_prior: Sequence[float] | None
    pose_sigma_m: float | None
    pose_yaw_deg: float | None
    pose_yaw_sigma_deg: float | None
    angular_rate: Sequence[float] | None
    velocity: Sequence[float] | None


@dataclass(frozen=True)
class Query:
    """One call's options besides its scans, the priors as the messages sent (made, and so
    checked, by ``gravity_message``, ``pose_prior_message`` and ``motion_message``)."""

    map_id: str
    encoding: str | None
    bandwidth_kbps: float | None
    prepare: bool
    map_version: str
    gravity: pb.Gravity | None
    pose_prior: pb.PosePrior | None
    motion: pb.SweepMotion | None
    timeout: float | None = None

    @classmethod
    def of(cls, map_id: str, kw: QueryKeywords) -> Query:
        """The query of a call given ``kw``: bad priors fail here, before anything is sent,
        and so does a keyword no localize method takes (a TypeError, as for any function)."""
        unknown = kw.keys() - QueryKeywords.__optional_keys__
        if unknown:
            raise TypeError(f"unexpected keyword argument(s): {', '.join(sorted(unknown))}")
        return cls(
            map_id,
            kw.get("encoding"),
            kw.get("bandwidth_kbps"),
            kw.get("prepare", True),
            kw.get("map_version", ""),
            gravity_message(kw.get("gravity"), kw.get("roll_pitch_deg"), kw.get("gravity_sigma_deg", 1.0)),
            pose_prior_message(
                kw.get("pose_prior"),
                kw.get("pose_sigma_m"),
                kw.get("pose_yaw_deg"),
                kw.get("pose_yaw_sigma_deg"),
            ),
            motion_message(kw.get("angular_rate"), kw.get("velocity")),
            kw.get("timeout"),
        )


class LocalizeCall:
    """One unary localization. ``request()`` prepares the scan (CPU work: the asyncio client
    runs it in a thread) and makes the request; after a ``PreconditionError``, ``resend(err)``
    says whether to send ``request()`` once more; ``result`` reads the answer, with
    ``bytes_sent`` counting every request made."""

    def __init__(
        self,
        query: Query,
        points: Any,
        request_id: str,
        prepare: PrepareFn,
        sensor: SensorEncoder | None,
    ) -> None:
        self.query = query
        self.request_id = request_id
        self._points = points
        self._prepare = prepare
        self._sensor = sensor
        self._sent: Prepared | None = None
        self._resent = False
        self.bytes_sent = 0

    def request(self) -> pb.LocalizeRequest:
        q = self.query
        self._sent = self._prepare(self._points, self._sensor, None)
        req = pb.LocalizeRequest(
            map_id=q.map_id,
            request_id=self.request_id,
            scan=pb.Scan(payload=self._sent.payload),
            map_version=q.map_version,
            gravity=q.gravity,
            pose_prior=q.pose_prior,
            motion=q.motion,
        )
        self.bytes_sent += req.ByteSize()
        return req

    def resend(self, err: PreconditionError) -> bool:
        """Whether the refusal is the server asking for the intrinsics it lost (restarted, or
        its cache moved on) for a scan that went with the sensor id alone: then the encoder
        forgets that it sent them, so the next request carries them. Once per call."""
        sent, sensor = self._sent, self._sensor
        if self._resent or sensor is None or sent is None:
            return False
        if sent.encoding != "sensor-range" or sent.with_intrinsics or not err.unknown_sensor:
            return False
        sensor.forget()
        self._resent = True
        return True

    def result(self, resp: pb.LocalizeResponse, latency_ms: float) -> LocalizeResult:
        encoding = self._sent.encoding if self._sent is not None else ""
        return result_from_proto(
            resp.result, bytes_sent=self.bytes_sent, encoding=encoding, latency_ms=latency_ms
        )


class StreamRequests:
    """A stream's request builder (``build(request_id, scan)``: the request and its size):
    one gravity prior for every scan unless a scan brings its own, and the pose prior with
    the first scan only, since after it the server tracks the stream's own fixes (a scan
    resent after a reconnect carries it again, harmlessly). Called from the feeding thread."""

    def __init__(self, query: Query, prepare: PrepareFn) -> None:
        self.query = query
        self._prepare = prepare
        self._first: str | None = None
        self._lock = threading.Lock()

    def __call__(self, rid: str, scan: Any) -> tuple[pb.LocalizeStreamRequest, int]:
        q = self.query
        points, gravity_here = scan_gravity(scan, q.gravity)
        if isinstance(points, SensorScan):  # a fresh encoder: the intrinsics go with each scan
            prepared = self._prepare(points.points, SensorEncoder(points.sensor), points.ranges)
        else:
            prepared = self._prepare(points, None, None)
        with self._lock:
            if self._first is None:
                self._first = rid
            first = rid == self._first
        req = pb.LocalizeStreamRequest(
            map_id=q.map_id,
            request_id=rid,
            scan=pb.Scan(payload=prepared.payload),
            map_version=q.map_version,
            gravity=gravity_here,
            pose_prior=q.pose_prior if first else None,
            motion=q.motion,
        )
        return req, req.ByteSize()
