"""One localization request, shared by the gRPC and REST front ends:
scan bytes -> points -> admitted job (lease the map, m.localize with the deadline, the
gravity prior and this server's voxel budget) -> outcome.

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
from collections.abc import Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from soar.geometry.gravity import GravityPrior
from soar.mappkg import DeadlineExceeded, Localization, MapError
from soar.pose.tracking import PosePrior
from soar.scan import ScanTooLarge
from soar_service import memory
from soar_service.errors import ServiceError, deadline, failed_precondition, invalid, unavailable
from soar_service.executor import AdmissionExecutor
from soar_service.priors import SweepMotion
from soar_service.registry import MapRegistry, check_map_id
from soar_service.results import LocalizeOutcome
from soar_service.settings import Settings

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
class _Job:
    """One admitted scan and everything its answer reports about it."""

    map_id: str
    points: np.ndarray
    times: np.ndarray | None
    request_id: str
    deadline_at: float
    version: str | None
    decode_ms: float
    received_at: float
    queued_at: float
    gravity: GravityPrior | None
    pose_prior: PosePrior | None
    motion: SweepMotion | None
    prior_source: str

    def timings(self, loc: Localization, started: float) -> dict[str, float]:
        timings = {k: float(v) for k, v in dict(loc.timings).items()}
        timings["decode_ms"] = self.decode_ms
        timings["queue_ms"] = 1000.0 * (started - self.queued_at)
        timings["total_ms"] = 1000.0 * (time.monotonic() - self.received_at)
        return timings

    def outcome(self, map_version: str, loc: Localization, started: float) -> LocalizeOutcome:
        """The map's localization of this scan as the answer both front ends send."""
        return LocalizeOutcome(
            request_id=self.request_id,
            map_id=self.map_id,
            map_version=map_version,
            success=bool(loc.success),
            pose=np.asarray(loc.pose, dtype=np.float64).reshape(4, 4),
            num_points=len(self.points),  # as received; the map saw the prepared scan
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
            prior_source=self.prior_source if self.pose_prior is not None else "none",
        )


class Localizer:
    def __init__(self, settings: Settings, registry: MapRegistry, executor: AdmissionExecutor) -> None:
        self.settings = settings
        self.registry = registry
        self.executor = executor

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

    def require_map(self, map_id: str) -> None:
        """A well-formed id of a map in the store, else INVALID_ARGUMENT / NOT_FOUND: both
        front ends ask before reading the scan, so a bad map costs no decoding."""
        check_map_id(map_id)
        self.registry.require(map_id)

    def submit(
        self,
        map_id: str,
        points: np.ndarray,
        *,
        request_id: str,
        deadline_at: float,
        version: str | None = None,
        decode_ms: float = 0.0,
        received_at: float | None = None,
        gravity: GravityPrior | None = None,
        pose_prior: PosePrior | None = None,
        motion: SweepMotion | None = None,
        times: np.ndarray | None = None,
        prior_source: str = "request",
    ) -> Future[LocalizeOutcome]:
        """Admit the work for one scan (RESOURCE_EXHAUSTED now when full).

        `pose_prior` (the request's, or a stream's last fix) asks for tracking; `times` (per
        point, from the payload) with `motion` deskew the sweep before anything else."""
        self.require_map(map_id)  # NOT_FOUND before taking a place in the queue
        job = _Job(
            map_id=map_id,
            points=points,
            times=times,
            request_id=request_id,
            deadline_at=deadline_at,
            version=version or None,
            decode_ms=decode_ms,
            received_at=received_at if received_at is not None else time.monotonic(),
            queued_at=time.monotonic(),
            gravity=gravity,
            pose_prior=pose_prior,
            motion=motion,
            prior_source=prior_source,
        )
        return self.executor.submit(functools.partial(self._run, job), deadline_at)

    def _run(self, job: _Job) -> LocalizeOutcome:
        """One admitted scan on a worker: lease the map, localize."""
        started = time.monotonic()
        with _as_service_errors(job.points), self.registry.lease(job.map_id, job.version) as model:
            loc = model.localize(
                job.points,
                deadline=job.deadline_at,
                gravity=job.gravity,
                pose_prior=job.pose_prior,
                times=job.times,
                motion=job.motion,
                max_voxels=self.settings.max_scan_voxels,
            )
        return job.outcome(model.version, loc, started)

    async def outcome(self, future: Future[LocalizeOutcome], deadline_at: float) -> LocalizeOutcome:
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

    def wait(self, future: Future[LocalizeOutcome], deadline_at: float) -> LocalizeOutcome:
        """Block until the outcome or the deadline (then DEADLINE_EXCEEDED; the job stops at
        its next stage boundary, or is dropped unstarted if still queued)."""
        import concurrent.futures

        try:
            return future.result(timeout=max(0.0, deadline_at - time.monotonic()))
        except concurrent.futures.TimeoutError as exc:
            future.cancel()
            raise deadline("deadline exceeded") from exc
        except ServiceError:
            raise
        except Exception as exc:
            log.exception("localization failed")
            raise ServiceError("INTERNAL", f"internal error: {type(exc).__name__}") from exc
