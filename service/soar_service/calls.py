"""The steps of one localization call that the REST route and the gRPC handlers share, free
of either transport: the call's priors as one value, the decoded scan handed to the
localizer with them, and the record of the call's end (the request counter and the one log
line). Each front end reads its own wire form into these and writes the outcome back in
its own (``LocalizeOutcome.to_json`` / ``to_proto``); everything between is here or in
``Localizer``, so a rule changed once holds for both."""

from __future__ import annotations

import logging
import time
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from soar.geometry.gravity import GravityPrior
from soar.pose.tracking import PosePrior
from soar_service import gravity as wire_gravity
from soar_service import priors as wire_priors
from soar_service.errors import invalid
from soar_service.localizer import Localizer
from soar_service.metrics import ServiceMetrics
from soar_service.results import LocalizeOutcome

# What each prior is called on the wire, for the message that refuses it given twice.
_WIRE_NAMES = {"gravity": "gravity", "pose": "pose_prior", "motion": "motion"}


@dataclass
class Priors:
    """What a request says besides its points: gravity, a pose prior, the sweep's motion."""

    gravity: GravityPrior | None = None
    pose: PosePrior | None = None
    motion: wire_priors.SweepMotion | None = None

    @classmethod
    def from_proto(cls, request: Any) -> Priors:
        """A gRPC request's priors (``LocalizeRequest`` or ``LocalizeStreamRequest``), each
        checked by the same parser as its REST forms; read in this order, so the first bad
        one is the one refused."""
        gravity = wire_gravity.from_proto(request)
        pose = wire_priors.pose_prior_from_proto(request)
        return cls(gravity, pose, wire_priors.motion_from_proto(request))

    def merged(self, outside: Priors) -> Priors:
        """The body's priors with those beside it (query, headers); each may come once only."""
        for name, what in _WIRE_NAMES.items():
            if getattr(self, name) is not None and getattr(outside, name) is not None:
                raise invalid(f"{what} is given twice: in the JSON body and as a query parameter or header")
        return Priors(
            self.gravity or outside.gravity, self.pose or outside.pose, self.motion or outside.motion
        )


@dataclass(frozen=True)
class Scan:
    """A decoded, checked scan: (N, 3) float32 points, per-point times if it carried them,
    and how long decoding took (reported in the answer's timings)."""

    points: np.ndarray
    times: np.ndarray | None = None
    decode_ms: float = 0.0


def elapsed_ms(since: float) -> float:
    """Milliseconds of ``time.monotonic()`` since ``since``."""
    return 1000.0 * (time.monotonic() - since)


def submit_scan(
    localizer: Localizer,
    map_id: str,
    scan: Scan,
    priors: Priors,
    *,
    request_id: str,
    deadline_at: float,
    version: str | None,
    received_at: float,
    prior_source: str = "request",
) -> Future[LocalizeOutcome]:
    """Admit one decoded scan with its priors (RESOURCE_EXHAUSTED now when full); an empty
    ``version`` (proto3's unset string) asks for the served one, as None does."""
    return localizer.submit(
        map_id,
        scan.points,
        request_id=request_id,
        deadline_at=deadline_at,
        version=version or None,
        decode_ms=scan.decode_ms,
        received_at=received_at,
        gravity=priors.gravity,
        pose_prior=priors.pose,
        motion=priors.motion,
        times=scan.times,
        prior_source=prior_source,
    )


def record_call(
    metrics: ServiceMetrics,
    log: logging.Logger,
    transport: str,
    map_id: str,
    request_id: str,
    code: str,
    outcome: LocalizeOutcome | None,
    started: float,
) -> None:
    """The end of one call: counted by map, code and transport, and logged once."""
    metrics.observe(transport, map_id, code, outcome)
    log.info(
        "localize %s %s",
        map_id,
        code,
        extra={
            "request_id": request_id,
            "map_id": map_id,
            "code": code,
            "latency_ms": round(elapsed_ms(started), 2),
            "transport": transport,
            "mode": outcome.mode if outcome is not None else None,
        },
    )
