"""The network's per-frame evaluation: predicted correspondences -> a pose solver -> a record.

Plugs into ``soar.evaluate.run_evaluation`` as its ``frame_fn``; metrics, calibration, plots and
JSON are the served route's own.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from soar.evaluate import FrameFn, frame_record
from soar.pose import Confidence, PoseResult, RansacParams, solve_pose

SOLVERS = ("own", "open3d")


def get_solver(name: str) -> Callable[..., PoseResult]:
    """The pose solver by name: ``own`` (soar.pose) or ``open3d`` (the reference)."""
    if name == "own":
        return solve_pose
    if name == "open3d":
        from soar.pose.reference import solve_pose_open3d

        return solve_pose_open3d
    raise ValueError(f"unknown solver {name!r}; choose one of {SOLVERS}")


def correspondence_frame(solver: str = "own", params: RansacParams | None = None) -> FrameFn:
    """A ``frame_fn`` for predictors with ``predict(points) -> (.src, .dst)`` (checkpoints, network maps)."""
    solve = get_solver(solver)
    params = params or RansacParams()

    def frame_fn(predictor: Any, frame: Any, confidence: Confidence | None, seed: int, gravity: str):
        t0 = time.perf_counter()
        result, reason = None, ""
        try:
            corr = predictor.predict(frame.points)
        except ValueError as exc:  # a scan the predictor refuses (too few points, ...) is a failed frame
            corr, reason = None, f"prediction refused: {exc}"
        t1 = time.perf_counter()
        if corr is not None:
            result = solve(corr.src, corr.dst, params, seed=seed)
            reason = result.reason
        t2 = time.perf_counter()
        timings = {"predict": (t1 - t0) * 1e3, "solver": (t2 - t1) * 1e3}
        return frame_record(frame, result, reason, confidence, timings)

    return frame_fn
