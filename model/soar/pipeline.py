"""One localization request on a cell map, step by step (numpy + onnxruntime, no torch).

    validate -> [deskew] -> gravity -> level + describe -> predict (ONNX) -> solve
             -> [gravity check] -> refine -> confidence

Gravity comes from the request (the drone's IMU), else from the scan itself. A request's
prior is checked against the map on every request: the solve's inliers give a 6-DoF refit
whose vertical is the map's; when it disagrees with the prior by more than the prior's own
sigma allows (``prior_tolerance_deg``), the scan is levelled again with the map's vertical and
the answer says so (gravity source ``request_corrected``). A prior so far off that the first
solve is weak is also tried against the scan's own estimate. Levelled
scans are solved with the 4-DoF RANSAC (yaw + translation). A scan levelled with its own
estimate is solved twice: the first pose's inliers give a 6-DoF refit, whose gravity is
the map's, and the scan is levelled again with it. Without any gravity the descriptors
are taken on the sensor's own axes and the pose is solved with the 6-DoF RANSAC. A map with
a surface layer then refines the pose point-to-plane (6-DoF: it also corrects the few tenths
of a degree by which an IMU's gravity is off).
Training, evaluation and serving all run these same functions.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from soar.geometry.descriptors import DescriptorConfig, ScanDescriptors, describe
from soar.geometry.gravity import GravityPrior, angle_deg, estimate_gravity, levelling_rotation
from soar.geometry.surface import SurfaceLayer
from soar.mapconfig import CellMapConfig
from soar.pose import PoseResult, kabsch, solve_pose
from soar.pose.params import solved
from soar.pose.ransac4 import solve_pose_4dof
from soar.pose.refine import refine_pose
from soar.pose.tracking import PosePrior, accept, heading_ok, registered, registrable, restrict, start_pose
from soar.scan import PreparedScan

INPUT = "descriptors"
OUTPUTS = ("xyz", "prob")
GRAVITY_MODES = ("auto", "scan", "none")
# A solve explaining fewer anchors than this is weak: right poses explain 30-80 %, wrong ones 1-3 %.
WEAK_INLIER_RATIO = 0.1
# How well the map's refit knows the vertical (1-sigma, degrees), and the least disagreement with
# a prior that counts as one (below it the refinement corrects what is left).
MAP_GRAVITY_SIGMA_DEG = 0.5
MIN_PRIOR_DISAGREEMENT_DEG = 1.0


def prior_tolerance_deg(sigma_deg: float) -> float:
    """How far the map's vertical may lie from a prior of this 1-sigma before the prior is overruled:
    three sigmas of the two together, at least ``MIN_PRIOR_DISAGREEMENT_DEG``."""
    return max(3.0 * float(np.hypot(sigma_deg, MAP_GRAVITY_SIGMA_DEG)), MIN_PRIOR_DISAGREEMENT_DEG)


@dataclass
class Solved:
    """What one pass of the pipeline found (pose sensor -> world)."""

    result: PoseResult
    pose: np.ndarray
    descriptors: ScanDescriptors | None  # None: registered to the surface (CellPipeline.register)
    gravity_source: str
    timings: dict[str, float] = field(default_factory=dict)
    candidates: np.ndarray | None = None  # (M, K, 3) world candidates the solver chose from
    mode: str = "global"  # "tracking": solved near a pose prior (soar.pose.tracking)


class CellPipeline:
    """The steps of a cell map; ``session`` is an onnxruntime session of the map's head."""

    def __init__(self, session: Any, config: CellMapConfig, files: dict[str, Any] | None = None) -> None:
        self.session = session
        self.config = config
        self.surface = None
        if config.surface is not None:
            path = (files or {}).get(config.surface)
            if path is None:
                raise ValueError(f"surface layer {config.surface!r} is not among the package files")
            self.surface = SurfaceLayer.load(path, cache=True)
        self.descriptors = config.descriptors  # a first pass may describe fewer anchors (localize)
        self.centre = config.centre

    # -- the steps ------------------------------------------------------------------------------
    def gravity(
        self, scan: PreparedScan, prior: GravityPrior | None, mode: str
    ) -> tuple[np.ndarray | None, str]:
        """(down vector or None, source) for a request."""
        if mode not in GRAVITY_MODES:
            raise ValueError(f"gravity mode must be one of {GRAVITY_MODES}, got {mode!r}")
        if mode == "none":
            return None, "none"
        if prior is not None and mode == "auto":
            return prior.vector, "request"
        down = scan_gravity(scan)
        return (None, "none") if down is None else (down, "scan")

    def predict(self, desc: ScanDescriptors) -> tuple[np.ndarray, np.ndarray]:
        """(world candidates (M, K, 3) float64, their probabilities (M, K))."""
        xyz, prob = self.session.run(list(OUTPUTS), {INPUT: desc.features})
        return xyz.astype(np.float64) + self.centre, prob.astype(np.float64)

    def solve(self, desc: ScanDescriptors, xyz: np.ndarray, prob: np.ndarray, levelled: bool, seed: int):
        """(PoseResult, pose sensor -> world)."""
        if levelled:
            res = solve_pose_4dof(desc.anchors, xyz, prob, self.config.ransac4, seed=seed)
            pose = np.eye(4)
            pose[:3, :3] = res.pose[:3, :3] @ desc.levelling
            pose[:3, 3] = res.pose[:3, 3]
            return res, pose
        k = xyz.shape[1]
        src = np.repeat(desc.anchors @ desc.levelling, k, axis=0)  # levelling is the identity here
        res = solve_pose(src, xyz.reshape(-1, 3), self.config.ransac6, seed=seed)
        return res, res.pose

    def run_once(
        self,
        scan: PreparedScan,
        down: np.ndarray | None,
        source: str,
        seed: int,
        deadline: float | None = None,
    ) -> Solved:
        check_deadline(deadline, "the descriptors")
        t0 = time.perf_counter()
        desc = described(scan, down, self.descriptors)
        t1 = time.perf_counter()
        check_deadline(deadline, "inference")
        xyz, prob = self.predict(desc)
        t2 = time.perf_counter()
        check_deadline(deadline, "pose solving")
        res, pose = self.solve(desc, xyz, prob, down is not None, seed)
        t3 = time.perf_counter()
        timings = {
            "describe_ms": (t1 - t0) * 1e3,
            "inference_ms": (t2 - t1) * 1e3,
            "solver_ms": (t3 - t2) * 1e3,
        }
        return Solved(res, pose, desc, source, timings, xyz)

    def localize(
        self,
        points: PreparedScan | np.ndarray,
        prior: GravityPrior | None = None,
        *,
        mode: str = "auto",
        seed: int = 0,
        deadline: float | None = None,
        pose_prior: PosePrior | None = None,
        max_anchors: int | None = None,
        register: bool = True,
    ) -> Solved:
        """The request's steps in order; ``deadline`` (time.monotonic()) is checked between them.
        ``max_anchors`` describes fewer anchors than the map's own cap (an even subset);
        ``register`` False skips the registration from a pose prior (a second pass that tried it).
        ``points`` already prepared (``soar.scan``); an array is taken as prepared."""
        scan = points if isinstance(points, PreparedScan) else PreparedScan.of(points)
        if max_anchors is not None and max_anchors < self.descriptors.max_anchors:
            fewer = copy.copy(self)
            fewer.descriptors = replace(self.descriptors, max_anchors=max_anchors)
            return fewer.localize(
                scan,
                prior,
                mode=mode,
                seed=seed,
                deadline=deadline,
                pose_prior=pose_prior,
                register=register,
            )
        t0 = time.perf_counter()
        down, source = self.gravity(scan, prior, mode)
        t_g = (time.perf_counter() - t0) * 1e3
        # Near a pose prior first (tracking): registration to the surface, else the head's search
        # near the prior; the whole map when neither finds what the prior allows.
        out, register_ms = None, 0.0
        if pose_prior is not None and down is not None and register and self.config.confidence_track:
            out, register_ms = self.register(scan, down, source, pose_prior)
            if out is not None:
                out.timings["gravity_ms"] = t_g
                return out
        if pose_prior is not None and down is not None:
            out = solve_near_prior(self, scan, down, source, pose_prior, seed, deadline)
        if out is None:
            out = self.run_once(scan, down, source, seed, deadline)
        if source == "scan" and out.mode == "global":
            out = self._level_from_map(scan, out, seed, deadline)
        elif source == "request" and prior is not None and out.mode == "global":
            out = self._check_prior(scan, prior, out, seed, deadline)
        out.timings["gravity_ms"] = t_g
        out.timings["register_ms"] = register_ms
        if out.result.success and self.surface is not None:
            check_deadline(deadline, "refinement")
            t1 = time.perf_counter()
            out.pose, st = refine_pose(
                scan.points, out.pose, self.surface, self.centre, self.config.refine, four_dof=False
            )
            out.result.stats.update(st)
            out.timings["refine_ms"] = (time.perf_counter() - t1) * 1e3
        return out

    def register(
        self, scan: PreparedScan, down: np.ndarray, source: str, prior: PosePrior
    ) -> tuple[Solved | None, float]:
        """Tracking without descriptors or the head: the scan registered to the surface layer from
        the prior (robust point-to-plane, ``soar.pose.refine``), kept when it converges where the
        prior allows (``soar.pose.tracking.registered``): (the answer or None, its time in ms).

        ``localize`` tries it only for a map whose build calibrated a confidence on such answers
        (``confidence_track``); a prior without a heading, or too loose for the refinement's reach,
        is not tried."""
        cfg = self.config
        if self.surface is None or not registrable(prior, cfg.tracking):
            return None, 0.0
        t0 = time.perf_counter()
        start = start_pose(levelling_rotation(down), prior)
        pose, st = refine_pose(scan.points, start, self.surface, self.centre, cfg.refine, four_dof=False)
        ms = (time.perf_counter() - t0) * 1e3
        if not registered(st, pose, prior, cfg.tracking):
            return None, ms
        n = int(st["refine_matches"])
        stats = st | {
            "num_inliers": float(n),
            "inlier_ratio": st["refine_fitness"],
            "residual_median": st["refine_residual_median"],
        }
        res = solved(pose, np.ones(n, dtype=bool), stats)
        return Solved(res, pose, None, source, {"register_ms": ms}, None, mode="tracking"), ms

    def _compete(
        self,
        scan: PreparedScan,
        out: Solved,
        down: np.ndarray,
        source: str,
        seed: int,
        deadline: float | None,
    ) -> Solved:
        """Solve again with another levelling; the solve with more inliers is kept (time of both)."""
        other = self.run_once(scan, down, source, seed, deadline)
        return _keep(other, out, other.result.num_inliers > out.result.num_inliers)

    def _level_from_map(self, scan: PreparedScan, first: Solved, seed: int, deadline: float | None) -> Solved:
        """A scan levelled with its own estimate: let the map say where the vertical is.

        On hilly ground the estimate is off by several degrees (the terrain's slope), which the
        descriptors at 55 m do not survive; a drone's own z axis is rarely more than a few degrees
        from the vertical either. So when the first solve is weak, the sensor's axes are tried as a
        second levelling (if they differ from the estimate) and the better solve (more inliers) is
        kept; its inliers give a 6-DoF fit whose vertical is the map's, and the scan is levelled
        with that and solved again, unless that vertical lies within ``MIN_PRIOR_DISAGREEMENT_DEG``
        of the one used (the refinement corrects so little; on flat ground the estimate is that good).
        """
        out = first
        own_down = np.array([0.0, 0.0, -1.0])
        assert first.descriptors is not None  # a global solve
        used = first.descriptors.levelling.T @ own_down
        weak = not first.result.success or first.result.inlier_ratio < WEAK_INLIER_RATIO
        if weak and float(used @ own_down) < np.cos(np.radians(1.0)):
            out = self._compete(scan, out, own_down, "scan", seed, deadline)
        if not out.result.success:
            return out
        refined = refit_gravity(out)
        if refined is None:
            return out
        assert out.descriptors is not None
        used = out.descriptors.levelling.T @ own_down
        if angle_deg(refined, used) <= MIN_PRIOR_DISAGREEMENT_DEG:
            return out  # within what the 6-DoF refinement corrects: a second pass would not change it
        second = self.run_once(scan, refined, "scan", seed, deadline)
        better = second.result.success and second.result.num_inliers >= 0.9 * out.result.num_inliers
        return _keep(second, out, better)

    def _check_prior(
        self, scan: PreparedScan, prior: GravityPrior, first: Solved, seed: int, deadline: float | None
    ) -> Solved:
        """The request's gravity against the map's: re-level when they disagree beyond the prior's sigma.

        A prior a few degrees off tilts the levelled descriptors and the 4-DoF solve keeps the tilt;
        when that first solve is weak the scan's own estimate competes (the better solve is kept).
        The kept solve's inliers give the map's vertical; if it lies further from the prior than
        ``prior_tolerance_deg(prior.sigma_deg)``, the scan is levelled with it and solved again;
        nearer, the two are combined by their sigmas and the scan is levelled again only when the
        combination moves the vertical by more than ``MIN_PRIOR_DISAGREEMENT_DEG``.
        """
        out = first
        weak = not first.result.success or first.result.inlier_ratio < WEAK_INLIER_RATIO
        if weak:
            est = scan_gravity(scan)
            if est is not None and angle_deg(est, prior.vector) > MIN_PRIOR_DISAGREEMENT_DEG:
                out = self._compete(scan, out, est, "request_corrected", seed, deadline)
        if not out.result.success:
            return out
        refined = refit_gravity(out)
        if refined is None:
            return out
        off = angle_deg(refined, prior.vector)
        out.result.stats["prior_disagreement_deg"] = off
        if off > prior_tolerance_deg(prior.sigma_deg):
            level = refined  # the prior is inconsistent with the map: the map's vertical alone
        else:
            # Consistent: the two combined by their sigmas; an honest, wide prior moves most.
            w_prior = 1.0 / max(prior.sigma_deg, 0.05) ** 2
            w_map = 1.0 / MAP_GRAVITY_SIGMA_DEG**2
            level = w_prior * prior.vector + w_map * refined
            level /= np.linalg.norm(level)
            if angle_deg(level, prior.vector) <= MIN_PRIOR_DISAGREEMENT_DEG:
                return out  # within what the refinement corrects
        second = self.run_once(scan, level, "request_corrected", seed, deadline)
        second.result.stats["prior_disagreement_deg"] = off
        better = second.result.success and second.result.num_inliers >= 0.9 * out.result.num_inliers
        return _keep(second, out, better)

    def confidence(self, solved: Solved) -> float:
        if not solved.result.success:
            return 0.0
        cfg = self.config
        if solved.descriptors is None and cfg.confidence_track is not None:
            return float(cfg.confidence_track.predict(solved.result.stats))
        model = cfg.confidence6 if solved.gravity_source == "none" else cfg.confidence4
        return float(model.predict(solved.result.stats))


class DeadlineExceeded(TimeoutError):
    """The request's deadline passed; the remaining stages were not run."""


def check_deadline(deadline: float | None, stage: str) -> None:
    """Raise DeadlineExceeded when ``deadline`` (a time.monotonic() value) has passed."""
    if deadline is not None and time.monotonic() > deadline:
        raise DeadlineExceeded(f"deadline exceeded before {stage}")


def solve_near_prior(
    pipeline: CellPipeline,
    scan: PreparedScan,
    down: np.ndarray,
    source: str,
    prior: PosePrior,
    seed: int,
    deadline: float | None = None,
) -> Solved | None:
    """One pass of a cell pipeline that tries tracking first: a Solved with mode "tracking",
    else the global solve of the same descriptors and head output (mode "global"), else None
    when the scan gives no descriptors or the tracking pass described fewer anchors than the
    global search needs.

    describe -> predict -> restrict near the prior -> 4-DoF RANSAC; the tracking answer stands
    only when the solve succeeds, lands where the prior allows and faces where its heading
    does. The global fallback reuses the descriptors and the head's output (the costly steps),
    so a failed prior costs one more RANSAC, not a second request."""
    params = pipeline.config.tracking
    cfg = pipeline.descriptors
    reduced = cfg.max_anchors > params.max_anchors
    if reduced:
        cfg = replace(cfg, max_anchors=params.max_anchors)
    check_deadline(deadline, "the descriptors")
    t0 = time.perf_counter()
    try:
        desc = described(scan, down, cfg)
    except ValueError:
        return None
    t1 = time.perf_counter()
    check_deadline(deadline, "inference")
    xyz, prob = pipeline.predict(desc)
    t2 = time.perf_counter()
    check_deadline(deadline, "pose solving")
    timings = {"describe_ms": (t1 - t0) * 1e3, "inference_ms": (t2 - t1) * 1e3}
    weights = restrict(desc.anchors, xyz, prob, prior, params)
    if weights is not None:
        res, pose = pipeline.solve(desc, xyz, weights, True, seed)
        timings["solver_ms"] = (time.perf_counter() - t2) * 1e3
        if res.success and accept(pose[:3, 3], prior, params) and heading_ok(pose, prior, params):
            return Solved(res, pose, desc, source, timings, xyz, mode="tracking")
    if reduced:  # the global search needs every anchor: the caller runs it afresh
        return None
    t3 = time.perf_counter()
    res, pose = pipeline.solve(desc, xyz, prob, True, seed)
    timings["solver_ms"] = timings.get("solver_ms", 0.0) + (time.perf_counter() - t3) * 1e3
    return Solved(res, pose, desc, source, timings, xyz, mode="global")


def described(scan: PreparedScan, down: np.ndarray | None, cfg: DescriptorConfig) -> ScanDescriptors:
    """``describe`` once per scan, levelling and config: the tiles of a tiled map, and the passes
    of one request that level alike, share it."""
    key = ("describe", None if down is None else tuple(float(v) for v in down), cfg)
    if key not in scan.memo:
        scan.memo[key] = describe(scan.points, down, cfg)
    return scan.memo[key]


def scan_gravity(scan: PreparedScan) -> np.ndarray | None:
    """The scan's own gravity estimate (None when it gives none), once per scan."""
    if "gravity" not in scan.memo:
        try:
            scan.memo["gravity"] = estimate_gravity(scan.points).vector
        except ValueError:
            scan.memo["gravity"] = None
    return scan.memo["gravity"]


def _keep(new: Solved, old: Solved, take_new: bool) -> Solved:
    """The chosen pass, carrying the time of both (a request pays for every pass it ran)."""
    kept, other = (new, old) if take_new else (old, new)
    for key, v in other.timings.items():
        kept.timings[key] = kept.timings.get(key, 0.0) + v
    return kept


def refit_gravity(solved: Solved, min_inliers: int = 6) -> np.ndarray | None:
    """Gravity (down, sensor frame) from a 6-DoF least-squares fit of a levelled solve's inliers."""
    res, desc, xyz = solved.result, solved.descriptors, solved.candidates
    if desc is None or xyz is None or not res.success or res.chosen is None or res.num_inliers < min_inliers:
        return None
    idx = np.flatnonzero(res.inlier_mask)
    src = desc.anchors[idx] @ desc.levelling  # levelled = R @ sensor, so sensor rows = levelled rows @ R
    full = kabsch(src, xyz[idx, res.chosen[idx]])
    return full[:3, :3].T @ np.array([0.0, 0.0, -1.0])
