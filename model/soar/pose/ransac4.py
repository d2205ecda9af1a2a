"""4-DoF RANSAC (yaw + translation) for levelled scans with several hypotheses per point.

Once gravity is known the pose has four degrees of freedom, so two correspondences fix
it. Each anchor of a scan brings ``K`` candidate world positions (the head's top-k
cells); a sample draws two candidates of two different anchors, weighted by the head's
probabilities. Two cheap checks run before any scoring: the height difference of the two
points and their horizontal distance must agree between scan and map (a levelled scan
keeps both). Hypotheses are scored preemptively (first on a fixed subset of anchors, the
best few on all), an anchor counts once with its best candidate, and the winner is refitted
by least squares on its inliers (2-D Procrustes for yaw, the mean for translation). Sampling
stops once a pair of two right candidates has been drawn with the wanted confidence, the odds
of one taken from the weight on the best pose's matched candidates
(``clean_pair_probability``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from soar.jit import njit
from soar.manifest_params import ManifestParams
from soar.pose.params import PoseResult, failure, solved
from soar.pose.support import runner_up_ratio, support_stats


@dataclass(frozen=True)
class Ransac4Params(ManifestParams):
    """Settings of the 4-DoF solver (the keys of ``manifest["ransac4"]``)."""

    KIND = "4-DoF RANSAC parameters"

    inlier_threshold: float = 2.0  # metres: the cell offsets are coarse, a wider threshold suits them
    pairs_per_round: int = 2048  # sampled candidate pairs per round
    max_rounds: int = 8
    preemptive_subset: int = 128  # anchors every hypothesis is first scored on
    full_scored: int = 32  # hypotheses scored on every anchor per round
    min_separation: float = 4.0  # metres between the two sampled scan points (conditions the yaw)
    confidence: float = 0.999
    min_inliers: int = 8
    refit_rounds: int = 3
    final_threshold: float = 1.0  # a last least-squares round on the inliers within this distance

    def __post_init__(self) -> None:
        for name in ("inlier_threshold", "min_separation", "final_threshold"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        for name in ("pairs_per_round", "max_rounds", "preemptive_subset", "full_scored", "min_inliers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {self.confidence}")


def yaw_matrix(yaw: np.ndarray) -> np.ndarray:
    """Rotations about z, (..., 3, 3)."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros((*np.shape(yaw), 3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 2, 2] = 1.0
    return out


def fit_4dof(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """Least-squares yaw and translation with dst = Rz(yaw) src + t (weighted 2-D Procrustes)."""
    w = np.ones(len(src)) if w is None else np.asarray(w, dtype=np.float64)
    ws = w.sum()
    ms, md = (w[:, None] * src).sum(0) / ws, (w[:, None] * dst).sum(0) / ws
    a, b = src[:, :2] - ms[:2], dst[:, :2] - md[:2]
    dot = (w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])).sum()
    cross = (w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])).sum()
    yaw = math.atan2(cross, dot)
    t = md - yaw_matrix(np.array(yaw)) @ ms
    return yaw, t


@njit
def _inlier_counts(
    yaw: np.ndarray, t: np.ndarray, src: np.ndarray, dst: np.ndarray, thr2: np.float32
) -> np.ndarray:
    """(H,) anchors whose best candidate lies within sqrt(thr2) under each hypothesis yaw (H,), t (H, 3);
    src (M, 3), dst (M, K, 3) float32. Compiled: float32 in numpy's order, no (H, M) residual array."""
    out, t32 = np.zeros(len(yaw), dtype=np.int64), t.astype(np.float32)
    for h in range(len(yaw)):
        c, s = np.float32(math.cos(yaw[h])), np.float32(math.sin(yaw[h]))
        for i in range(len(src)):
            px, py = c * src[i, 0] - s * src[i, 1] + t32[h, 0], s * src[i, 0] + c * src[i, 1] + t32[h, 1]
            pz, best = src[i, 2] + t32[h, 2], np.float32(np.inf)
            for k in range(dst.shape[1]):
                dx, dy, dz = px - dst[i, k, 0], py - dst[i, k, 1], pz - dst[i, k, 2]
                best = min(best, dx * dx + dy * dy + dz * dz)
            out[h] += best < thr2
    return out


def _sample(
    rng: np.random.Generator,
    cum: np.ndarray,
    n: int,
    k: int,
    src: np.ndarray,
    dst: np.ndarray,
    p: Ransac4Params,
) -> tuple[np.ndarray, np.ndarray]:
    """Hypotheses (yaw (H,), t (H, 3)) from ``n`` candidate pairs that pass the checks."""
    c = np.searchsorted(cum, rng.random((n, 2)) * cum[-1], side="right")
    c = np.minimum(c, len(cum) - 1)
    a = c // k
    ok = a[:, 0] != a[:, 1]
    c, a = c[ok], a[ok]
    flat = dst.reshape(-1, 3)
    s1, s2, d1, d2 = src[a[:, 0]], src[a[:, 1]], flat[c[:, 0]], flat[c[:, 1]]
    vs, vd = s2 - s1, d2 - d1
    ls = np.hypot(vs[:, 0], vs[:, 1])
    ld = np.hypot(vd[:, 0], vd[:, 1])
    thr = p.inlier_threshold
    ok = (ls > p.min_separation) & (np.abs(ls - ld) < thr) & (np.abs(vs[:, 2] - vd[:, 2]) < thr)
    vs, vd, s1, s2, d1, d2 = vs[ok], vd[ok], s1[ok], s2[ok], d1[ok], d2[ok]
    yaw = np.arctan2(vd[:, 1], vd[:, 0]) - np.arctan2(vs[:, 1], vs[:, 0])
    rz = yaw_matrix(yaw)
    t = (d1 + d2) / 2 - np.einsum("hij,hj->hi", rz, (s1 + s2) / 2)
    return yaw, t


def _checked(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | PoseResult:
    """(src (M, 3), dst (M, K, 3), weights (M, K)) as float64, or the failure they amount to."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if dst.ndim == 2:
        dst = dst[:, None, :]
    if src.ndim != 2 or src.shape[1] != 3 or dst.shape[0] != len(src) or dst.shape[2] != 3:
        raise ValueError(f"src must be (M, 3) and dst (M, K, 3); got {src.shape} and {dst.shape}")
    m, k = dst.shape[:2]
    if m < 2:
        return failure(m, f"fewer than 2 correspondences ({m})")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        return failure(m, "correspondences have NaN or infinite coordinates")
    w = np.ones((m, k)) if weights is None else np.clip(np.asarray(weights, dtype=np.float64), 0, None)
    if w.shape != (m, k) or not np.isfinite(w).all() or w.sum() <= 0:
        raise ValueError(f"weights must be ({m}, {k}) finite and not all zero")
    return src, dst, w


def clean_pair_probability(
    sc: np.ndarray, dc: np.ndarray, w: np.ndarray, yaw: float, t: np.ndarray, thr: float
) -> float:
    """Probability that one sampled pair is two right candidates, if the pose (yaw, t) is right.

    A sample draws two *candidates* by weight from all M x K of them, not two anchors: what counts
    is the weight on the candidate each inlier anchor matches, over the total weight. With three
    candidates per anchor of equal weight that is a third of the anchor inlier ratio, so its
    square is a ninth of the ratio squared that an anchor count would give.
    """
    mask, pick, _ = _assign(sc, dc, yaw, t, thr)
    right = w[np.flatnonzero(mask), pick[mask]].sum()
    return float(right / w.sum()) ** 2


@dataclass
class _Search:
    """What the sampling rounds found: the best hypothesis and every fully scored one."""

    best_n: int
    best: tuple[float, np.ndarray] | None
    yaw: np.ndarray
    t: np.ndarray
    counts: np.ndarray
    rounds: int


def _search(
    sc: np.ndarray, dc: np.ndarray, w: np.ndarray, params: Ransac4Params, rng: np.random.Generator
) -> _Search:
    """Sampling rounds with preemptive scoring, until the adaptive stopping bound is met."""
    m, k = dc.shape[:2]
    sc32, dc32 = sc.astype(np.float32), dc.astype(np.float32)
    cum = np.cumsum(w.reshape(-1))
    subset = rng.permutation(m)[: min(m, params.preemptive_subset)]
    thr2 = np.float32(params.inlier_threshold**2)  # compared in float32, as numpy 2 compared it
    best_n, best, p_clean = 0, None, 0.0
    pool_yaw, pool_t, pool_n = [], [], []
    rounds = 0
    for rounds in range(1, params.max_rounds + 1):
        yaw, t = _sample(rng, cum, params.pairs_per_round, k, sc, dc, params)
        if len(yaw) == 0:
            continue
        pre = _inlier_counts(yaw, t, sc32[subset], dc32[subset], thr2)
        top = np.argsort(-pre, kind="stable")[: params.full_scored]
        yaw, t = yaw[top], t[top]
        counts = _inlier_counts(yaw, t, sc32, dc32, thr2)
        pool_yaw.append(yaw)
        pool_t.append(t)
        pool_n.append(counts)
        i = int(np.argmax(counts))
        if counts[i] > best_n:
            best_n, best = int(counts[i]), (float(yaw[i]), t[i].copy())
            p_clean = clean_pair_probability(sc, dc, w, best[0], best[1], params.inlier_threshold)
        # Stop once a sample of two right candidates has been drawn with the wanted confidence.
        drawn = rounds * params.pairs_per_round
        if best_n > 0 and drawn * p_clean > -math.log(1 - params.confidence):
            break
    if not pool_n:
        empty = np.zeros(0)
        return _Search(0, None, empty, np.zeros((0, 3)), empty.astype(np.int64), rounds)
    cat = np.concatenate
    return _Search(best_n, best, cat(pool_yaw), cat(pool_t), cat(pool_n), rounds)


@njit
def _assign(
    sc: np.ndarray, dc: np.ndarray, yaw: float, t: np.ndarray, thr: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inlier mask, chosen candidate per anchor, its residual) under one pose (compiled: no (M, K))."""
    c, s, pick, r2 = math.cos(yaw), math.sin(yaw), np.zeros(len(sc), dtype=np.int64), np.full(len(sc), np.inf)
    for i in range(len(sc)):
        x, y = c * sc[i, 0] - s * sc[i, 1] + t[0], s * sc[i, 0] + c * sc[i, 1] + t[1]
        for k in range(dc.shape[1]):
            d2 = (x - dc[i, k, 0]) ** 2 + (y - dc[i, k, 1]) ** 2 + (sc[i, 2] + t[2] - dc[i, k, 2]) ** 2
            if d2 < r2[i]:  # strict: the first of equal residuals, as argmin took
                r2[i], pick[i] = d2, k
    return r2 < thr * thr, pick, np.sqrt(r2)


def _polish(sc: np.ndarray, dc: np.ndarray, yaw: float, t: np.ndarray, params: Ransac4Params):
    """Least-squares refits on the inliers, each kept while it holds 98 % of the most inliers any
    kept fit had (not of the previous round's: small losses must not add up), then one on the
    inliers within ``final_threshold``: (yaw, t, mask, pick, residuals)."""
    thr = params.inlier_threshold
    mask, pick, res = _assign(sc, dc, yaw, t, thr)
    most = int(mask.sum())  # the most inliers any accepted fit had: refits answer to it
    for _ in range(params.refit_rounds):
        if mask.sum() < 3:
            break
        yaw_n, t_n = fit_4dof(sc[mask], dc[mask, pick[mask]])
        mask_n, pick_n, res_n = _assign(sc, dc, yaw_n, t_n, thr)
        if mask_n.sum() < 0.98 * most:
            break
        same = np.array_equal(mask_n, mask)
        yaw, t, mask, pick, res = yaw_n, t_n, mask_n, pick_n, res_n
        most = max(most, int(mask.sum()))
        if same:
            break
    tight = mask & (res < params.final_threshold)
    if tight.sum() >= max(3, params.min_inliers // 2):
        yaw, t = fit_4dof(sc[tight], dc[tight, pick[tight]])
        mask, pick, res = _assign(sc, dc, yaw, t, thr)
    return yaw, t, mask, pick, res


def solve_pose_4dof(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    params: Ransac4Params = Ransac4Params(),
    seed: int = 0,
) -> PoseResult:
    """Levelled scan points src (M, 3) -> candidates dst (M, K, 3) in the world: yaw + translation.

    ``weights`` (M, K) are the candidates' sampling weights (the head's probabilities). The pose is
    levelled frame -> world. Never raises on degenerate input: ``success`` False with a reason.
    """
    checked = _checked(src, dst, weights)
    if isinstance(checked, PoseResult):
        return checked
    src, dst, w = checked
    m = len(src)
    # Centre in float64 (world coordinates may be large); score in float32 on centred values.
    mu_s, mu_d = src.mean(0), dst.reshape(-1, 3).mean(0)
    sc, dc = src - mu_s, dst - mu_d
    found = _search(sc, dc, w, params, np.random.default_rng(seed))
    stats: dict[str, Any] = {"rounds": float(found.rounds), "hypotheses_scored": float(len(found.counts))}
    if found.best is None:
        return failure(m, "no sample passed the height and distance checks", stats)
    rots = yaw_matrix(found.yaw)
    positions = found.t + mu_d - np.einsum("hij,j->hi", rots, mu_s)
    stats["runner_up_ratio"] = runner_up_ratio(found.counts, rots, positions, int(np.argmax(found.counts)))
    stats["hypothesis_inliers"] = float(found.best_n)
    yaw_b, t_b, mask, pick, res = _polish(sc, dc, found.best[0], found.best[1], params)
    n_in = int(mask.sum())
    stats.update(support_stats(src, mask, res, None))  # the yaw's degeneracy: the spread below
    stats["yaw_deg"] = math.degrees(yaw_b)
    pose = np.eye(4)
    pose[:3, :3] = yaw_matrix(np.array(yaw_b))
    pose[:3, 3] = t_b + mu_d - pose[:3, :3] @ mu_s
    if n_in < params.min_inliers:
        return failure(m, f"too few inliers ({n_in} < {params.min_inliers})", stats)
    if stats["spread_mid"] < params.inlier_threshold:
        return failure(m, "the inliers lie along one line: the yaw is undetermined", stats)
    return solved(pose, mask, stats, chosen=pick)
