"""Vectorised RANSAC on 3-D correspondences: the own pose solver.

Follows Open3D's ``registration_ransac_based_on_correspondence`` with the paper's settings (3-point
samples, edge-length check, distance check, adaptive stopping) and adds what it lacks: batches of
hypotheses in numpy, the cheap edge-length check on every sampled triplet before any fit, only
survivors fitted (batched SVD) and scored, and a least-squares refit on the inliers at the end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from soar.pose.kabsch import kabsch, kabsch_batch
from soar.pose.params import PoseResult, RansacParams, failure, solved
from soar.pose.support import judge, runner_up_ratio, support_stats

SAMPLE_SIZE = 3
MIN_BATCH = 256  # below this the per-batch numpy overhead dominates
MAX_BATCH = 4096
SCORE_CHUNK = 2_000_000  # hypotheses x correspondences scored at once (bounds memory to ~50 MB)


def iterations_needed(inlier_ratio: float, confidence: float, sample_size: int = SAMPLE_SIZE) -> float:
    """Samples needed to draw one all-inlier sample with probability ``confidence``."""
    p = inlier_ratio**sample_size
    if p <= 0.0:
        return math.inf
    if p >= 1.0:
        return 0.0
    return math.ceil(math.log(1.0 - confidence) / math.log1p(-p))


def _edge_check(sc: np.ndarray, dc: np.ndarray, idx: np.ndarray, similarity: float) -> np.ndarray:
    """Open3D's CorrespondenceCheckerBasedOnEdgeLength on samples idx (B, 3) -> indices of survivors.

    Every edge pair must satisfy l_dst > s * l_src and l_src > s * l_dst (strict, as in Open3D, so
    coincident points fail). Squared lengths, and each edge tested only on the previous survivors:
    most random triplets fail the first edge, so the check costs little more than one edge.
    """
    keep = np.arange(len(idx))
    sim2 = similarity * similarity
    for i, j in ((0, 1), (1, 2), (0, 2)):
        a, b = idx[keep, i], idx[keep, j]
        es, ed = sc[a] - sc[b], dc[a] - dc[b]
        ls, ld = np.einsum("ij,ij->i", es, es), np.einsum("ij,ij->i", ed, ed)
        keep = keep[(ld > ls * sim2) & (ls > ld * sim2)]
        if len(keep) == 0:
            break
    return keep


def _non_collinear(s: np.ndarray) -> np.ndarray:
    """Samples whose source triangle has a height above 1e-3 of its longest edge (a fit is defined)."""
    a, b = s[:, 1] - s[:, 0], s[:, 2] - s[:, 0]
    area2 = np.linalg.norm(np.cross(a, b), axis=1)
    longest = np.max(np.linalg.norm(np.stack([a, b, s[:, 2] - s[:, 1]], axis=1), axis=2), axis=1)
    return area2 > 1e-3 * longest**2 + 1e-12


def _score(r: np.ndarray, t: np.ndarray, src_t: np.ndarray, dst_t: np.ndarray, thr2: float):
    """Inlier counts and inlier sums of squared residuals of hypotheses (S, 3, 3), (S, 3).

    src_t, dst_t: centred coordinates (3, M) float32. Elementwise (S, M) maths instead of a BLAS
    product with an inner size of 3: on two cores BLAS threading made that several times slower.
    float32 is exact enough on centred coordinates (1e-4 m at 1 km) for a 0.6 m threshold.
    """
    m = src_t.shape[1]
    counts = np.empty(len(r), dtype=np.int64)
    sse = np.empty(len(r))
    r32, t32 = r.astype(np.float32), t.astype(np.float32)
    step = max(1, SCORE_CHUNK // max(m, 1))
    for a in range(0, len(r), step):
        rc, tc = r32[a : a + step], t32[a : a + step]
        d2 = np.zeros((len(rc), m), dtype=np.float32)
        for i in range(3):
            p = rc[:, i, 0, None] * src_t[0]
            p += rc[:, i, 1, None] * src_t[1]
            p += rc[:, i, 2, None] * src_t[2]
            p += tc[:, i, None]
            p -= dst_t[i]
            p *= p
            d2 += p
        inl = d2 < thr2
        counts[a : a + step] = inl.sum(axis=1)
        sse[a : a + step] = (d2 * inl).sum(axis=1, dtype=np.float64)
    return counts, sse


def squared_residuals(pose: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Squared residuals ||R src + t - dst||^2 (M,) of a pose on correspondences."""
    diff = src @ pose[:3, :3].T + pose[:3, 3] - dst
    return np.einsum("mi,mi->m", diff, diff)


def validate(src, dst) -> tuple[np.ndarray, np.ndarray] | PoseResult:
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.size == 0 or dst.size == 0:
        return failure(0, "no correspondences")
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both have shape (M, 3); got {src.shape} and {dst.shape}")
    m = len(src)
    if m < SAMPLE_SIZE:
        return failure(m, f"fewer than {SAMPLE_SIZE} correspondences ({m})")
    bad = ~(np.isfinite(src).all(axis=1) & np.isfinite(dst).all(axis=1))
    if bad.any():
        return failure(m, f"{int(bad.sum())} correspondences have NaN or infinite coordinates")
    return src, dst


@dataclass
class _Hypotheses:
    """Every scored hypothesis of the sampling rounds (centred frames) and how many were drawn."""

    r: np.ndarray  # (H, 3, 3)
    t: np.ndarray  # (H, 3)
    counts: np.ndarray  # (H,) inliers
    sse: np.ndarray  # (H,) squared error of the inliers
    drawn: int


def _sample_rounds(sc: np.ndarray, dc: np.ndarray, params: RansacParams, rng: np.random.Generator):
    """Batched minimal samples, checked before scoring, until the adaptive stopping bound is met."""
    m = len(sc)
    sc_t, dc_t = np.ascontiguousarray(sc.T, np.float32), np.ascontiguousarray(dc.T, np.float32)
    thr2 = params.inlier_threshold**2
    best = (0, math.inf)  # (count, sse), compared as Open3D does: more inliers, then lower error
    hyp_r, hyp_t, hyp_n, hyp_e = [], [], [], []
    done, needed, batch = 0, math.inf, MIN_BATCH
    while done < min(needed, params.max_iterations):
        # Small first batches (easy scans stop after one); grow while the stopping bound stays far.
        remaining = min(needed, params.max_iterations) - done
        b = int(min(max(min(remaining, batch), MIN_BATCH), params.max_iterations - done))
        batch = min(2 * batch, MAX_BATCH)
        idx = rng.integers(0, m, size=(b, SAMPLE_SIZE))
        done += b
        keep = _edge_check(sc, dc, idx, params.edge_length)
        s3, d3 = sc[idx[keep]], dc[idx[keep]]  # (k, 3, 3) survivors only
        ok = _non_collinear(s3)
        s3, d3 = s3[ok], d3[ok]
        if len(s3) == 0:
            continue
        r, t = kabsch_batch(s3, d3)
        if params.distance_check:
            res = np.matmul(s3, r.transpose(0, 2, 1)) + t[:, None] - d3
            ok = (np.einsum("bki,bki->bk", res, res) < thr2).all(axis=1)
            r, t = r[ok], t[ok]
            if len(r) == 0:
                continue
        counts, sse = _score(r, t, sc_t, dc_t, thr2)
        hyp_r.append(r)
        hyp_t.append(t)
        hyp_n.append(counts)
        hyp_e.append(sse)
        i = int(np.lexsort((sse, -counts))[0])
        if (counts[i], -sse[i]) > (best[0], -best[1]):
            best = (int(counts[i]), float(sse[i]))
            needed = iterations_needed(best[0] / m, params.confidence)
    if not hyp_n:
        return None, done
    cat = np.concatenate
    return _Hypotheses(cat(hyp_r), cat(hyp_t), cat(hyp_n), cat(hyp_e), done), done


def _refit(pose: np.ndarray, src: np.ndarray, dst: np.ndarray, params: RansacParams, stats: dict):
    """Least squares on the inliers beats the minimal sample: refits, each kept while it holds 98 %
    of the most inliers any kept fit had (small losses must not add up). (pose, d2, mask)."""
    thr2 = params.inlier_threshold**2
    d2 = squared_residuals(pose, src, dst)
    mask = d2 < thr2
    most = int(mask.sum())
    stats["refits"] = 0.0
    for _ in range(params.refit_rounds):
        if mask.sum() < SAMPLE_SIZE:
            break
        cand = kabsch(src[mask], dst[mask])
        cd2 = squared_residuals(cand, src, dst)
        cmask = cd2 < thr2
        if cmask.sum() < 0.98 * most:
            break
        stats["refits"] += 1.0
        same = np.array_equal(cmask, mask)
        pose, d2, mask = cand, cd2, cmask
        most = max(most, int(mask.sum()))
        if same:
            break
    return pose, d2, mask


def solve_pose(src, dst, params: RansacParams = RansacParams(), seed: int = 0) -> PoseResult:
    """Pose (sensor -> world) from correspondences src (M, 3) sensor frame -> dst (M, 3) world.

    Never raises on degenerate data (too few, NaN, collinear or coincident points, all outliers): the
    result then has ``success`` False, the identity pose and ``stats["reason"]``. Deterministic per seed.
    """
    checked = validate(src, dst)
    if isinstance(checked, PoseResult):
        return checked
    src, dst = checked
    m = len(src)
    # Centre both clouds in float64: conditions the fits and keeps large (UTM) world values exact.
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    hyp, done = _sample_rounds(src - mu_s, dst - mu_d, params, np.random.default_rng(seed))
    stats: dict = {"iterations": float(done), "hypotheses_scored": float(len(hyp.counts) if hyp else 0)}
    if hyp is None:
        return failure(m, "no sample passed the edge-length and distance checks", stats)
    ib = int(np.lexsort((hyp.sse, -hyp.counts))[0])  # most inliers, then lowest error
    positions = hyp.t + mu_d - np.einsum("bij,j->bi", hyp.r, mu_s)  # sensor positions in the world
    stats["runner_up_ratio"] = runner_up_ratio(hyp.counts, hyp.r, positions, ib)
    stats["hypothesis_inliers"] = float(hyp.counts[ib])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = hyp.r[ib], positions[ib]
    pose, d2, mask = _refit(pose, src, dst, params, stats)
    stats.update(support_stats(src, mask, np.sqrt(d2), params.inlier_threshold))
    reason = judge(stats, params.min_inliers)
    if reason:
        return failure(m, reason, stats)
    return solved(pose, mask, stats)
