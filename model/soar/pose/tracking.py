"""Tracking: localizing near a pose prior instead of over the whole map.

A prior (a coarse GNSS fix, a ground station's estimate, a stream's last fix widened by the
time since) bounds where the sensor can be. Every scan anchor at horizontal range r from
the sensor then lies within r + gate of the prior's position (gate = a few sigma), or,
with a yaw prior, near the prior's position plus the anchor rotated by that yaw. The
head's candidates outside that region get no sampling weight, so RANSAC draws its
hypotheses from candidates near the prior only (fewer outliers, and the right mode when the
map repeats itself elsewhere); scoring still counts every anchor and candidate, so inliers
and confidence mean what they mean globally. The solve is then checked against the prior:
a pose outside the gate, or a failed solve, is no tracking answer and the global search
runs instead; the answer's mode says which gave the pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from soar.manifest_params import ManifestParams

DEFAULT_YAW_SIGMA_DEG = 10.0


@dataclass(frozen=True)
class PosePrior:
    """A rough sensor position in the map frame with its 1-sigma; optionally a yaw (degrees,
    counter-clockwise about the map's vertical from its x axis) with its 1-sigma."""

    position: tuple[float, float, float]
    sigma_m: float
    yaw_deg: float | None = None
    yaw_sigma_deg: float = DEFAULT_YAW_SIGMA_DEG

    def __post_init__(self) -> None:
        p = tuple(float(v) for v in self.position)
        if len(p) != 3 or not all(math.isfinite(v) for v in p):
            raise ValueError("pose prior position must be three finite numbers")
        if not (math.isfinite(self.sigma_m) and self.sigma_m > 0):
            raise ValueError(f"pose prior sigma_m must be a positive number of metres, got {self.sigma_m}")
        if self.yaw_deg is not None and not math.isfinite(self.yaw_deg):
            raise ValueError("pose prior yaw_deg must be finite")
        if not (math.isfinite(self.yaw_sigma_deg) and 0 < self.yaw_sigma_deg <= 180):
            raise ValueError(f"pose prior yaw_sigma_deg must be in (0, 180], got {self.yaw_sigma_deg}")
        object.__setattr__(self, "position", p)

    @property
    def xyz(self) -> np.ndarray:
        return np.asarray(self.position, dtype=np.float64)

    def widened(self, extra_m: float) -> PosePrior:
        """The same prior with its sigma grown by ``extra_m`` (time since the fix times a speed)."""
        return PosePrior(self.position, self.sigma_m + max(0.0, extra_m), self.yaw_deg, self.yaw_sigma_deg)


@dataclass(frozen=True)
class TrackingParams(ManifestParams):
    """How a pose prior restricts the search (the keys of ``manifest["tracking"]``)."""

    KIND = "tracking parameters"

    gate_sigmas: float = 3.0  # the region a prior allows: this many sigma around it
    min_gate_m: float = 10.0  # never narrower (the head's cells and offsets are metres-coarse)
    vertical_slack_m: float = 5.0  # a candidate's height may miss the anchor's by this beyond the gate
    min_anchors: int = 12  # anchors left with a candidate near the prior, below: no tracking
    max_sigma_m: float = 500.0  # a prior this loose restricts nothing: search globally
    # Anchors a tracking pass describes (the map's own count when lower). Near a prior fewer
    # anchors suffice, and describing and the head cost in proportion to them; fewer inliers
    # make the calibrated confidence lower, never higher (the safe side of the calibration).
    max_anchors: int = 384
    # Registration to the surface layer from the prior (``register``): tried when the prior has a
    # heading and is at most this loose; the refinement's first stage matches within 4 m, so a
    # prior further off than that rarely converges (and is then refused, not trusted).
    register_max_sigma_m: float = 10.0
    register_max_yaw_sigma_deg: float = 20.0
    # The share of the scan's points on the map's surface (right registrations of the demo scans:
    # 0.95-1.0; one converged from a prior 7-12 m off: 0.55, which the calibrated confidence sees).
    register_min_fitness: float = 0.5
    # The matched surface normals' weakest direction, as the share of the matches constraining it
    # (the smallest eigenvalue of their mean outer product): below it a translation is unobservable
    # (flat ground alone leaves the horizontal free, one wall a direction along it).
    register_min_constraint: float = 0.02


def gate_m(prior: PosePrior, params: TrackingParams) -> float:
    return max(params.min_gate_m, params.gate_sigmas * prior.sigma_m)


def near_prior(
    anchors: np.ndarray, candidates: np.ndarray, prior: PosePrior, params: TrackingParams = TrackingParams()
) -> np.ndarray:
    """(M, K) mask of the candidates a prior allows.

    ``anchors`` (M, 3) are levelled sensor-frame points (gravity along -z), ``candidates``
    (M, K, 3) their world positions from the head."""
    gate = gate_m(prior, params)
    a = np.asarray(anchors, dtype=np.float64)
    c = np.asarray(candidates, dtype=np.float64)
    p = prior.xyz
    reach = np.hypot(a[:, 0], a[:, 1])  # (M,) how far from the sensor each anchor is
    if prior.yaw_deg is None:
        centre = np.broadcast_to(p[:2], (len(a), 2))
        radius = gate + reach
    else:
        yaw = math.radians(prior.yaw_deg)
        cy, sy = math.cos(yaw), math.sin(yaw)
        centre = p[:2] + np.column_stack([cy * a[:, 0] - sy * a[:, 1], sy * a[:, 0] + cy * a[:, 1]])
        # A yaw error of 3 sigma moves an anchor at range r by up to 2 r sin(1.5 sigma).
        swing = 2.0 * np.sin(min(math.pi / 2, math.radians(1.5 * params.gate_sigmas * prior.yaw_sigma_deg)))
        radius = gate + reach * swing
    horizontal = np.hypot(c[..., 0] - centre[:, None, 0], c[..., 1] - centre[:, None, 1])
    vertical = np.abs(c[..., 2] - (p[2] + a[:, None, 2]))
    return (horizontal <= radius[:, None]) & (vertical <= gate + params.vertical_slack_m)


def restrict(
    anchors: np.ndarray,
    candidates: np.ndarray,
    weights: np.ndarray,
    prior: PosePrior,
    params: TrackingParams = TrackingParams(),
) -> np.ndarray | None:
    """The head's sampling weights (M, K) with every candidate outside the prior's region at
    zero, or None when too few anchors keep one there (or the prior is too loose to help).

    Only the sampling is restricted: every anchor and candidate still counts when a pose is
    scored, so a tracking answer's inliers, ratio and confidence mean what a global one's do."""
    if prior.sigma_m > params.max_sigma_m:
        return None
    mask = near_prior(anchors, candidates, prior, params)
    w = np.where(mask, np.clip(np.asarray(weights, dtype=np.float64), 0.0, None), 0.0)
    if int((w.sum(axis=1) > 0).sum()) < params.min_anchors:
        return None
    return w


def heading_ok(pose: np.ndarray, prior: PosePrior, params: TrackingParams = TrackingParams()) -> bool:
    """Whether a pose's heading (the sensor's x axis in the map) is one the prior's yaw allows."""
    if prior.yaw_deg is None:
        return True
    heading = math.degrees(math.atan2(pose[1, 0], pose[0, 0]))
    off = (heading - prior.yaw_deg + 180.0) % 360.0 - 180.0
    return abs(off) <= params.gate_sigmas * prior.yaw_sigma_deg


def start_pose(levelling: np.ndarray, prior: PosePrior) -> np.ndarray:
    """The pose a registration starts from: levelled by gravity, turned to the prior's heading
    (``levelling`` keeps the sensor's own heading, so the yaw is applied after it), at its position."""
    yaw = math.radians(prior.yaw_deg or 0.0)
    c, s = math.cos(yaw), math.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ levelling
    pose[:3, 3] = prior.xyz
    return pose


def registrable(prior: PosePrior, params: TrackingParams = TrackingParams()) -> bool:
    """Whether a registration from this prior is worth its few milliseconds."""
    return (
        prior.yaw_deg is not None
        and prior.sigma_m <= params.register_max_sigma_m
        and prior.yaw_sigma_deg <= params.register_max_yaw_sigma_deg
    )


def registered(stats: dict[str, float], pose: np.ndarray, prior: PosePrior, params: TrackingParams) -> bool:
    """Whether a registration's result is a tracking answer: converged on enough surface, with
    every direction constrained, where the prior allows and facing where it allows."""
    return (
        "refine_reason" not in stats
        and stats.get("refine_fitness", 0.0) >= params.register_min_fitness
        and stats.get("refine_constraint", 0.0) >= params.register_min_constraint
        and accept(pose[:3, 3], prior, params)
        and heading_ok(pose, prior, params)
    )


def accept(position: np.ndarray, prior: PosePrior, params: TrackingParams = TrackingParams()) -> bool:
    """Whether a solved sensor position is one the prior allows (else: run the global search)."""
    d = np.asarray(position, dtype=np.float64)[:3] - prior.xyz
    gate = gate_m(prior, params)
    return bool(math.hypot(d[0], d[1]) <= gate and abs(d[2]) <= gate + params.vertical_slack_m)
