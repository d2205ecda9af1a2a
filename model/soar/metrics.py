"""The paper's evaluation metrics and the confidence calibration metrics: pure numpy.

Errors: translation ||t_gt - t_est|| in metres, rotation = angle of R_gt^T R_est in degrees (by
atan2, see ``soar.rotations.rotation_angle_deg``).
Per sequence: SR (5 m AND 5 degrees), Recall@1 at 5 m (translation only), RTE/RRE (mean errors over
the successful frames), mean and median of both errors over the frames that got a pose. Rates are
fractions.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from soar.rotations import rotation_angle_deg

SUCCESS_T_M = 5.0
SUCCESS_R_DEG = 5.0


def translation_error(pose_gt: np.ndarray, pose_est: np.ndarray) -> np.ndarray:
    """||t_gt - t_est|| of (..., 4, 4) poses, metres."""
    gt, est = np.asarray(pose_gt, dtype=np.float64), np.asarray(pose_est, dtype=np.float64)
    return np.linalg.norm(gt[..., :3, 3] - est[..., :3, 3], axis=-1)


def rotation_error(pose_gt: np.ndarray, pose_est: np.ndarray) -> np.ndarray:
    """Angle of R_gt^T R_est of (..., 4, 4) poses (or (..., 3, 3) rotations), degrees."""
    gt, est = np.asarray(pose_gt, dtype=np.float64), np.asarray(pose_est, dtype=np.float64)
    rel = np.swapaxes(gt[..., :3, :3], -1, -2) @ est[..., :3, :3]
    return rotation_angle_deg(rel)


def is_success(t_err, r_err, t_thr: float = SUCCESS_T_M, r_thr: float = SUCCESS_R_DEG) -> np.ndarray:
    """Within t_thr metres AND r_thr degrees (NaN errors count as failures)."""
    t, r = np.asarray(t_err, dtype=np.float64), np.asarray(r_err, dtype=np.float64)
    return (t <= t_thr) & (r <= r_thr)


def sequence_summary(
    t_err: Sequence[float], r_err: Sequence[float], t_thr: float = SUCCESS_T_M, r_thr: float = SUCCESS_R_DEG
) -> dict[str, float]:
    """The paper's columns for one sequence.

    A frame the solver returned no pose for comes in as NaN (or inf): it fails SR and Recall@1, and the
    mean and median errors are over the frames with a pose, whose fraction is ``solved``.
    """
    t = np.asarray(t_err, dtype=np.float64)
    r = np.asarray(r_err, dtype=np.float64)
    if t.shape != r.shape or t.ndim != 1:
        raise ValueError(f"t_err and r_err must be equal-length 1-D sequences, got {t.shape} and {r.shape}")
    n = len(t)
    nan = float("nan")
    solved = np.isfinite(t) & np.isfinite(r)
    ok = is_success(t, r, t_thr, r_thr)
    ts, rs = t[solved], r[solved]
    return {
        "sr": float(ok.mean()) if n else nan,
        "recall_5m": float((t <= t_thr).mean()) if n else nan,
        "rte_m": float(t[ok].mean()) if ok.any() else nan,
        "rre_deg": float(r[ok].mean()) if ok.any() else nan,
        "mean_t_m": float(ts.mean()) if len(ts) else nan,
        "mean_r_deg": float(rs.mean()) if len(rs) else nan,
        "median_t_m": float(np.median(ts)) if len(ts) else nan,
        "median_r_deg": float(np.median(rs)) if len(rs) else nan,
        "solved": float(solved.mean()) if n else nan,
        "frames": n,
    }


# -- calibration of a probability (the confidence) against binary outcomes ------------------------


def _check_probs(probs, outcomes) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(probs, dtype=np.float64).reshape(-1)
    y = np.asarray(outcomes, dtype=np.float64).reshape(-1)
    if p.shape != y.shape:
        raise ValueError(f"{p.size} probabilities but {y.size} outcomes")
    if not np.isfinite(p).all() or (p < 0).any() or (p > 1).any():
        raise ValueError("probabilities must be finite and within [0, 1]")
    return p, y


def expected_calibration_error(probs, outcomes, bins: int = 10) -> float:
    """ECE: bin-weighted |mean outcome - mean probability| over equal-width bins of [0, 1]."""
    p, y = _check_probs(probs, outcomes)
    if p.size == 0:
        return float("nan")
    idx = np.minimum((p * bins).astype(int), bins - 1)
    ece = 0.0
    for b in range(bins):
        sel = idx == b
        if sel.any():
            ece += sel.mean() * abs(y[sel].mean() - p[sel].mean())
    return float(ece)


def brier_score(probs, outcomes) -> float:
    """Mean squared difference between probability and outcome (0 is perfect, 0.25 a coin)."""
    p, y = _check_probs(probs, outcomes)
    return float(np.mean((p - y) ** 2)) if p.size else float("nan")


def auroc(scores, outcomes) -> float:
    """Area under the ROC curve by ranks (Mann-Whitney U), ties at average rank; NaN with one class."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(outcomes, dtype=bool).reshape(-1)
    if s.shape != y.shape:
        raise ValueError(f"{s.size} scores but {y.size} outcomes")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    # Average ranks over runs of equal scores.
    starts = np.flatnonzero(np.r_[True, sorted_s[1:] != sorted_s[:-1]])
    ends = np.r_[starts[1:], len(s)]
    for a, b in zip(starts, ends, strict=True):
        ranks[order[a:b]] = 0.5 * (a + b - 1) + 1.0
    u = ranks[y].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def reliability_curve(probs, outcomes, bins: int = 10) -> dict[str, list[float]]:
    """Per non-empty bin: mean probability, observed frequency and count."""
    p, y = _check_probs(probs, outcomes)
    idx = np.minimum((p * bins).astype(int), bins - 1)
    out: dict[str, list[float]] = {"mean_prob": [], "frequency": [], "count": []}
    for b in range(bins):
        sel = idx == b
        if sel.any():
            out["mean_prob"].append(float(p[sel].mean()))
            out["frequency"].append(float(y[sel].mean()))
            out["count"].append(float(sel.sum()))
    return out


def calibration_summary(probs, outcomes, bins: int = 10) -> dict[str, float]:
    p, y = _check_probs(probs, outcomes)
    return {
        "ece": expected_calibration_error(p, y, bins),
        "brier": brier_score(p, y),
        "auroc": auroc(p, y),
        "frames": int(p.size),
        "success_rate": float(y.mean()) if y.size else float("nan"),
        "mean_confidence": float(p.mean()) if p.size else float("nan"),
    }


def plot_reliability(
    probs, outcomes, path: Path, bins: int = 10, title: str = "Confidence reliability"
) -> Path:
    """Reliability diagram (observed success frequency vs predicted probability) as a PNG."""
    plt = pyplot()
    curve = reliability_curve(probs, outcomes, bins)
    summary = calibration_summary(probs, outcomes, bins)
    fig, (ax, axh) = plt.subplots(2, 1, figsize=(5, 6), height_ratios=[3, 1], sharex=True)
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    ax.plot(curve["mean_prob"], curve["frequency"], "o-", label="confidence")
    ax.set_ylabel("observed success frequency")
    scores = f"ECE {summary['ece']:.3f}  Brier {summary['brier']:.3f}  AUROC {summary['auroc']:.3f}"
    ax.set_title(f"{title}\n{scores}")
    ax.legend(loc="upper left")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    axh.hist(np.asarray(probs, dtype=np.float64), bins=bins, range=(0, 1), color="grey")
    axh.set_xlabel("predicted probability of success (5 m, 5 deg)")
    axh.set_ylabel("frames")
    fig.tight_layout()
    return save_figure(fig, plt, path)


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display): the plots of metrics and evaluation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, plt, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
