"""One localization request, the one path of the gRPC and REST front ends: map checked ->
scan read -> admitted job (lease the map, m.localize with the deadline, the priors and this
server's voxel budget) -> outcome -> the call counted and logged. Each front end reads its
wire form into a ``Call`` and a ``Scan`` and writes the outcome back in its own
(``LocalizeResult.to_json`` / ``to_proto``, the client's own answer type); everything between
is ``Localizer.localize``.

Decoding and the shape and count checks run on the caller's thread and are not counted by
admission (bad input is answered without taking a worker); the map's work runs in the bounded
pool. The decoded points go to the map as they are: its Scan stage (``soar.scan``) drops what
no sensor returns, deskews, reduces to one point per voxel of the map's size and applies the
budget, the same way in process and served.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
import uuid
from collections.abc import Awaitable, Callable, Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from soar.mappkg import DeadlineExceeded, Localization, MapError
from soar.pose.tracking import PosePrior
from soar.rotations import matrix_to_quaternion
from soar.scan import ScanTooLarge
from soar_client.results import LocalizeResult, Timings
from soar_service import memory
from soar_service.errors import ServiceError, deadline, failed_precondition, invalid, unavailable
from soar_service.executor import AdmissionExecutor
from soar_service.fleet import FleetRecorder
from soar_service.metrics import ServiceMetrics
from soar_service.registry import MapRegistry
from soar_service.settings import Settings
from soar_service.stream_track import StreamTrack
from soar_service.wire.priors import Priors

log = logging.getLogger("soar_service.localizer")

# grpcio reports about 1e9 s remaining for a call without a deadline: anything past a day
# is no deadline at all.
NO_DEADLINE_S = 86_400.0

# REST content types of plain point files (debugging uploads) -> soar_client.pointfiles format.
FILE_CONTENT_TYPES = {
    "application/x-pcd": "pcd",
    "application/x-ply": "ply",
    "application/x-kitti-bin": "bin",
    "application/x-npy": "npy",
}
FILE_FORMATS = ("pcd", "ply", "bin", "npy")


def new_request_id() -> str:
    return uuid.uuid4().hex[:16]


def elapsed_ms(since: float) -> float:
    """Milliseconds of ``time.monotonic()`` since ``since``."""
    return 1000.0 * (time.monotonic() - since)


@contextmanager
def _as_service_errors(points: np.ndarray) -> Iterator[None]:
    """The map's failures as the service's: its deadline, an unloadable map, unusable points
    (e.g. too few after voxelization); a big scan's freed pages go back to the system."""
    try:
        yield
    except ServiceError:
        raise
    except DeadlineExceeded as exc:
        raise deadline(f"deadline exceeded during localization: {exc}") from exc
    except ScanTooLarge as exc:
        raise ServiceError("PAYLOAD_TOO_LARGE", str(exc)) from exc
    except MapError as exc:
        raise unavailable(str(exc)) from exc
    except ValueError as exc:
        raise invalid(str(exc)) from exc
    finally:
        if len(points) >= memory.TRIM_AFTER_POINTS:
            memory.trim()  # hand a big scan's freed pages back to the system now


@dataclass(frozen=True)
class Call:
    """One localization request as a front end read it from its wire form, its scan aside."""

    transport: str  # "grpc", "grpc-stream" or "rest": what the call is counted and logged as
    map_id: str
    request_id: str
    version: str | None = None  # None or "" (proto3's unset string): the served version
    remaining_s: float | None = None  # the caller's time left; None: the default deadline
    track: StreamTrack | None = None  # a stream's last fix: the prior of a scan with none


@dataclass(frozen=True)
class Scan:
    """A decoded, checked scan: (N, 3) float32 points, per-point times if it carried them, the
    priors its request gave, and how long decoding took (reported in the answer's timings)."""

    points: np.ndarray
    times: np.ndarray | None
    priors: Priors
    decode_ms: float


@dataclass(frozen=True)
class _Job:
    """One admitted scan and everything its answer reports about it."""

    call: Call
    scan: Scan
    pose_prior: PosePrior | None  # the request's, or its stream's last fix
    deadline_at: float
    received_at: float
    queued_at: float

    def timings(self, loc: Localization, started: float) -> Timings:
        timings = {k: float(v) for k, v in dict(loc.timings).items() if k in Timings.__dataclass_fields__}
        timings["decode_ms"] = self.scan.decode_ms
        timings["queue_ms"] = 1000.0 * (started - self.queued_at)
        timings["total_ms"] = elapsed_ms(self.received_at)
        return Timings(**timings)

    def outcome(self, map_version: str, loc: Localization, started: float) -> LocalizeResult:
        """The map's localization of this scan as the answer both front ends send."""
        pose = np.asarray(loc.pose, dtype=np.float64).reshape(4, 4)
        return LocalizeResult(
            request_id=self.call.request_id,
            map_id=self.call.map_id,
            map_version=map_version,
            success=bool(loc.success),
            pose=pose,
            translation=pose[:3, 3].copy(),
            quaternion=np.asarray(matrix_to_quaternion(pose[:3, :3]), dtype=np.float64),
            num_points=len(self.scan.points),  # as received; the map saw the prepared scan
            points_dropped=int(loc.points_dropped),
            num_correspondences=int(loc.num_correspondences),
            num_inliers=int(loc.num_inliers),
            inlier_ratio=float(loc.inlier_ratio),
            confidence=float(loc.confidence),
            timings=self.timings(loc, started),
            gravity_source=loc.gravity_source,
            status=loc.status,
            mode=loc.mode,
            deskewed=loc.deskewed,
        )


class Localizer:
    def __init__(
        self, settings: Settings, registry: MapRegistry, executor: AdmissionExecutor, metrics: ServiceMetrics
    ) -> None:
        self.settings = settings
        self.registry = registry
        self.executor = executor
        self.metrics = metrics
        self.fleet = FleetRecorder()  # the fleet view's recent fixes

    # ---- input -----------------------------------------------------------------------------
    def decode_payload(self, payload: bytes, content_type: str = "") -> np.ndarray:
        """The points of ``decode_timed`` (REST forms that carry no times use this)."""
        return self.decode_timed(payload, content_type)[0]

    def decode_timed(self, payload: bytes, content_type: str = "") -> tuple[np.ndarray, np.ndarray | None]:
        """Scan bytes -> (checked (N, 3) float32, per-point times or None); CodecError and friends
        become INVALID_ARGUMENT, a sensor id without intrinsics here FAILED_PRECONDITION.

        `content_type` is the wire's Scan.content_type (REST: the body's Content-Type): empty
        is the codec payload. `soar_client.codec.decode_scan` reads every accepted type, the
        one implementation for client and server."""
        from soar_client import codec

        if not payload:
            raise invalid("empty scan payload")
        try:
            scan = codec.decode_scan(
                payload, content_type=content_type or None, max_points=self.settings.max_points
            )
        except codec.UnknownSensorError as exc:
            # Not a bad scan: this process never got (or has evicted) the sensor's intrinsics,
            # and the client puts that right by resending them. The message names the id.
            raise failed_precondition(str(exc)) from exc
        except ValueError as exc:  # CodecError is a ValueError
            raise invalid(f"bad scan payload: {exc}") from exc
        points = self.check_points(scan.points)
        times = None
        if scan.times is not None and len(scan.times) == len(points) and np.isfinite(scan.times).all():
            times = np.asarray(scan.times, dtype=np.float32)
        return points, times

    def decode_file(self, data: bytes, fmt: str) -> np.ndarray:
        from soar_client import pointfiles

        if fmt not in FILE_FORMATS:
            raise invalid(f"unknown point file format {fmt!r}: expected one of {', '.join(FILE_FORMATS)}")
        if not data:
            raise invalid("empty point file")
        try:
            points = pointfiles.read_points(data, fmt)
        except ValueError as exc:  # PointFileError is a ValueError
            raise invalid(f"bad {fmt} file: {exc}") from exc
        return self.check_points(points)

    def check_points(self, points: object) -> np.ndarray:
        try:
            arr = np.asarray(points, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise invalid(f"points are not numbers: {exc}") from exc
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise invalid(f"points must have shape (N, 3), got {arr.shape}")
        n = arr.shape[0]
        if n == 0:
            raise invalid("scan has no points")
        if n < self.settings.min_points:
            raise invalid(f"scan has {n} points, fewer than the minimum {self.settings.min_points}")
        if n > self.settings.max_points:
            raise invalid(f"scan has {n} points, more than the maximum {self.settings.max_points}")
        # NaN, inf and returns beyond range are the map's Scan stage's to drop and count.
        return np.ascontiguousarray(arr)

    # ---- execution -------------------------------------------------------------------------
    def deadline_at(self, remaining_s: float | None) -> float:
        """Absolute time.monotonic() deadline from the caller's remaining time.

        No deadline (None, or the near-infinite time_remaining() grpcio reports for a call
        without one) gets the default; any deadline is capped at `max_deadline_s`, so no
        request holds a worker longer and no timeout overflows a wait."""
        s = self.settings
        if remaining_s is None or not math.isfinite(remaining_s) or remaining_s > NO_DEADLINE_S:
            remaining_s = s.default_deadline_s
        return time.monotonic() + min(max(0.0, remaining_s), s.max_deadline_s)

    async def localize(self, call: Call, read: Callable[[], Awaitable[Scan]]) -> LocalizeResult:
        """One request, whichever front end it came by: the map checked (once, and before
        ``read``, so a bad map costs no upload or decoding), the scan read, its work admitted
        (RESOURCE_EXHAUSTED at once when full) and awaited until the deadline, and the call's
        end counted and logged however it ended."""
        started = time.monotonic()
        deadline_at = self.deadline_at(call.remaining_s)
        code, outcome = "INTERNAL", None
        try:
            # INVALID_ARGUMENT / NOT_FOUND, on the loop: a dict lookup for a served map, one
            # listing of its directory for another, cheaper than a hop to a thread.
            self.registry.require(call.map_id)
            scan = await read()
            pose = scan.priors.pose
            if pose is None and call.track is not None:
                pose = call.track.prior(started)
            job = _Job(call, scan, pose, deadline_at, started, time.monotonic())
            future = self.executor.submit(functools.partial(self._run, job), deadline_at)
            outcome = await self._wait(future, deadline_at)
            if call.track is not None:
                call.track.update(outcome.status, outcome.pose)
            code = "OK"
            return outcome
        except ServiceError as err:
            code = err.code
            raise
        except asyncio.CancelledError:
            # grpc.aio cancels the handler when the client's deadline fires: count that as the
            # deadline it is (the sync server answered DEADLINE_EXCEEDED itself), else a cancel.
            code = "DEADLINE_EXCEEDED" if time.monotonic() >= deadline_at - 1e-3 else "CANCELLED"
            raise
        finally:
            self._record(call, code, outcome, started)

    def _run(self, job: _Job) -> LocalizeResult:
        """One admitted scan on a worker: lease the map, localize."""
        started = time.monotonic()
        call, scan = job.call, job.scan
        with _as_service_errors(scan.points), self.registry.lease(call.map_id, call.version or None) as model:
            loc = model.localize(
                scan.points,
                deadline=job.deadline_at,
                gravity=scan.priors.gravity,
                pose_prior=job.pose_prior,
                times=scan.times,
                motion=scan.priors.motion,
                max_voxels=self.settings.max_scan_voxels,
            )
        return job.outcome(model.version, loc, started)

    async def _wait(self, future: Future[LocalizeResult], deadline_at: float) -> LocalizeResult:
        """Await the outcome on the event loop until the deadline (then DEADLINE_EXCEEDED).

        A caller that goes away (its task cancelled) cancels the job if it is still queued;
        a job already running stops at its own deadline."""
        wrapped = asyncio.wrap_future(future)
        try:
            return await asyncio.wait_for(wrapped, timeout=max(0.0, deadline_at - time.monotonic()))
        except TimeoutError as exc:
            future.cancel()
            raise deadline("deadline exceeded") from exc
        except asyncio.CancelledError:
            future.cancel()
            raise
        except ServiceError:
            raise
        except Exception as exc:
            log.exception("localization failed")
            raise ServiceError("INTERNAL", f"internal error: {type(exc).__name__}") from exc

    def _record(self, call: Call, code: str, outcome: LocalizeResult | None, started: float) -> None:
        """The end of one call: counted by map, code and transport, and logged once, under its
        front end's logger ("grpc-stream" is gRPC's) as before the path was shared."""
        latency_ms = elapsed_ms(started)
        self.metrics.observe(call.transport, call.map_id, code, outcome)
        self.fleet.record(call, code, outcome, latency_ms)
        logging.getLogger(f"soar_service.{call.transport.split('-')[0]}").info(
            "localize %s %s",
            call.map_id,
            code,
            extra={
                "request_id": call.request_id,
                "map_id": call.map_id,
                "code": code,
                "latency_ms": round(latency_ms, 2),
                "transport": call.transport,
                "mode": outcome.mode if outcome is not None else None,
            },
        )
