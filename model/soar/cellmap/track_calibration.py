"""The confidence of tracking answers registered from a pose prior, calibrated at build time.

A registration (``CellPipeline.register``) has no RANSAC, so its answers get a model of their
own, fitted like the global one on the map's held-out frames, each registered (IMU and scan
gravity) from the priors a drone sends: ``near`` (a stream's last fix), ``far`` (beyond the
refinement's reach: what converges there is mostly wrong), ``flipped`` (heading 180 degrees
off), and mirrored decoys, all wrong. Labels are the truth (5 m, 5 degrees); a registration the
gates refuse adds nothing (the global search answers those).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from soar.metrics import is_success, rotation_error, translation_error
from soar.pipeline import scan_gravity
from soar.pose import Confidence
from soar.pose.tracking import PosePrior
from soar.scan import prepare_scan

# (position offset range in metres, yaw offset range in degrees, prior sigma m, yaw sigma deg)
PRIORS = {
    "near": ((0.0, 2.0), (0.0, 4.0), 5.0, 5.0),
    "far": ((6.0, 12.0), (10.0, 30.0), 5.0, 10.0),
    "flipped": ((0.0, 1.0), (180.0, 180.0), 5.0, 5.0),
}


def _prior(pose: np.ndarray, kind: str, rng: np.random.Generator) -> PosePrior:
    (d_lo, d_hi), (y_lo, y_hi), sigma, yaw_sigma = PRIORS[kind]
    heading = math.degrees(math.atan2(pose[1, 0], pose[0, 0]))
    ang = rng.uniform(0, 2 * np.pi)
    dist = rng.uniform(d_lo, d_hi)
    xyz = pose[:3, 3] + dist * np.array([math.cos(ang), math.sin(ang), 0.0])
    yaw = heading + rng.choice([-1.0, 1.0]) * rng.uniform(y_lo, y_hi)
    return PosePrior(tuple(xyz), sigma, yaw, yaw_sigma)


def _records(
    model: Any, frames: list[Any], decoys: list[Any], seed: int
) -> tuple[list[dict[str, Any]], list[bool]]:
    rng = np.random.default_rng([seed, 0x7AC])
    pipeline, limits = model.pipeline, model.scan_limits()
    stats: list[dict[str, Any]] = []
    labels: list[bool] = []
    for frames_of, kinds, wrong in ((frames, tuple(PRIORS), False), (decoys, ("near",), True)):
        for frame in frames_of:
            scan = prepare_scan(frame.points, limits)
            imu = getattr(frame, "gravity", None)
            own = scan_gravity(scan)  # None: too few points for an estimate, the IMU's only
            downs = [d for d in (imu, own) if d is not None]
            for down in downs:
                for kind in kinds:
                    prior = _prior(frame.pose, kind, rng)
                    solved, _ = pipeline.register(scan, np.asarray(down, dtype=np.float64), "request", prior)
                    if solved is None:
                        continue
                    t_err = translation_error(frame.pose, solved.pose)
                    right = bool(is_success(t_err, rotation_error(frame.pose, solved.pose)))
                    stats.append(solved.result.stats)
                    labels.append(right and not wrong)
    return stats, labels


def calibrate_tracking(
    model: Any, frames: list[Any], decoys: list[Any], seed: int
) -> tuple[Confidence, dict[str, Any]]:
    """(the tracking confidence for ``manifest["confidence_tracking"]``, its report)."""
    stats, labels = _records(model, frames, decoys, seed)
    conf = Confidence().fit_auto(stats, labels)
    probs = conf.predict_many(stats)
    right = np.asarray(labels, dtype=bool)
    report = {
        "answers": len(labels),
        "right": int(right.sum()),
        "model": conf.kind,
        "max_wrong_confidence": float(probs[~right].max()) if (~right).any() else 0.0,
        "min_right_confidence": float(probs[right].min()) if right.any() else 0.0,
    }
    return conf, report
