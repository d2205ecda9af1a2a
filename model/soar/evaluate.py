"""Evaluation: scans -> the served pipeline -> the paper's metrics, plots, JSON.

A frame is localized by ``MapModel.localize``, the very call the service makes, with the
frame's gravity as the evaluation asks (``frame_prior``). Sequences are anything with ``len``
and ``seq[i]`` giving ``.points``, ``.pose``, ``.timestamp`` (and a ``.name``). Another route
(the paper network's, in ``soar_paper``) passes its own ``frame_fn`` and reuses the rest.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from soar import metrics
from soar.package import json_safe
from soar.pose import Confidence

# Where a cell map's levelling comes from in an evaluation: the data set's IMU (the ground truth's
# attitude where it records none), the scan itself, or nowhere (6-DoF on the sensor's axes).
GRAVITY = ("imu", "scan", "none")


def _numeric(stats: Mapping[str, Any]) -> dict[str, float | None]:
    """JSON-safe numeric solver stats (NaN -> None)."""
    out: dict[str, float | None] = {}
    for k, v in stats.items():
        if isinstance(v, bool | int | float | np.floating | np.integer):
            out[k] = float(v) if math.isfinite(float(v)) else None
    return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def frame_prior(frame: Any, gravity: str) -> tuple[Any, str]:
    """(gravity prior, localize mode) of a frame under an evaluation's gravity setting.

    ``imu`` uses the data set's IMU gravity; a data set without one (KITTI odometry) is levelled
    with its ground-truth attitude, declared at a 0.3-degree sigma, which is kinder than an IMU.
    """
    from soar.geometry.gravity import GravityPrior

    if gravity not in GRAVITY:
        raise ValueError(f"gravity must be one of {GRAVITY}, got {gravity!r}")
    if gravity == "imu":
        g = getattr(frame, "gravity", None)
        sigma = float(getattr(frame, "gravity_sigma_deg", 1.0))
        prior = GravityPrior(tuple(g), sigma) if g is not None else GravityPrior.from_pose(frame.pose, 0.3)
        return prior, "auto"
    return None, gravity


def frame_record(
    frame: Any,
    outcome: Any,
    reason: str,
    confidence: Confidence | None,
    timings_ms: dict[str, float],
    **extra: Any,
) -> dict[str, Any]:
    """The per-frame record of an outcome (a PoseResult or a Localization; None when refused)."""
    gt = np.asarray(frame.pose, dtype=np.float64)
    solved = outcome is not None and bool(outcome.success)
    t_err = float(metrics.translation_error(gt, outcome.pose)) if solved else math.nan
    r_err = float(metrics.rotation_error(gt, outcome.pose)) if solved else math.nan
    stats = _numeric(outcome.stats) if outcome is not None else {}
    conf = None
    if confidence is not None:
        conf = float(confidence.predict(stats)) if solved else 0.0
    return {
        "index": int(frame.index) if hasattr(frame, "index") else None,
        "timestamp": float(getattr(frame, "timestamp", math.nan)),
        "t_err": _finite_or_none(t_err),
        "r_err": _finite_or_none(r_err),
        "success": bool(solved and metrics.is_success(t_err, r_err)),
        "solved": solved,
        "reason": reason,
        "num_correspondences": int(outcome.num_correspondences) if outcome is not None else 0,
        "num_inliers": int(outcome.num_inliers) if solved else 0,
        "inlier_ratio": float(outcome.inlier_ratio) if solved else 0.0,
        "confidence": conf,
        **extra,
        "timings_ms": timings_ms,
        "gt_pose": gt.tolist(),
        "est_pose": outcome.pose.tolist() if solved else None,
        "stats": stats,
    }


def evaluate_frame(
    model: Any,
    frame: Any,
    confidence: Confidence | None = None,
    seed: int = 0,
    gravity: str = "imu",
    deskew: bool = True,
) -> dict[str, Any]:
    """One frame -> its per-frame record (errors, success, inliers, confidence, timings, poses).

    A cell map's frame: the whole serving pipeline (``MapModel.localize``) with the frame's gravity
    and, with ``deskew``, its per-point time and sweep motion where the data set records them."""
    prior, mode = frame_prior(frame, gravity)
    times = getattr(frame, "times", None) if deskew else None
    motion = getattr(frame, "motion", None) if deskew else None
    t0 = time.perf_counter()
    try:
        sweep = {"times": times, "motion": motion} if times is not None and motion is not None else {}
        loc = model.localize(frame.points, gravity=prior, gravity_mode=mode, seed=seed, **sweep)
        reason = str(loc.stats.get("reason", ""))
    except ValueError as exc:
        loc, reason = None, f"prediction refused: {exc}"
    total = (time.perf_counter() - t0) * 1e3
    solver_ms = loc.timings.get("solver_ms", 0.0) if loc is not None else 0.0
    timings = {"predict": total - solver_ms, "solver": solver_ms, "total": total}
    source = loc.gravity_source if loc is not None else "none"
    rec = frame_record(frame, loc, reason, confidence, timings, gravity_source=source)
    # The served answer's own confidence (the map's model for the solver mode that ran) and status.
    rec["pipeline_confidence"] = float(loc.confidence) if loc is not None else 0.0
    rec["status"] = str(getattr(loc, "status", "failed"))
    rec["deskewed"] = bool(getattr(loc, "deskewed", False))
    return rec


# The per-frame step of an evaluation: (predictor, frame, confidence, seed, gravity) -> record;
# a step that deskews takes ``deskew=False`` to leave a sweep as the sensor gave it.
FrameFn = Callable[..., dict[str, Any]]


def summarize(frames: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The paper's columns plus timings and mean inlier ratio for a list of per-frame records."""
    t = [math.nan if f["t_err"] is None else f["t_err"] for f in frames]
    r = [math.nan if f["r_err"] is None else f["r_err"] for f in frames]
    out: dict[str, Any] = metrics.sequence_summary(t, r)
    if frames:
        pred = [f["timings_ms"]["predict"] for f in frames]
        solve = [f["timings_ms"]["solver"] for f in frames]
        out["predict_ms_p50"] = float(np.median(pred))
        out["solver_ms_p50"] = float(np.median(solve))
        out["solver_ms_p99"] = float(np.percentile(solve, 99))
        total = [
            f["timings_ms"].get("total", f["timings_ms"]["predict"] + f["timings_ms"]["solver"])
            for f in frames
        ]
        out["query_ms_p50"] = float(np.median(total))
        out["query_ms_p90"] = float(np.percentile(total, 90))
        out["inlier_ratio_mean"] = float(np.mean([f["inlier_ratio"] for f in frames]))
    return out


def evaluate_sequence(
    predictor: Any,
    sequence: Any,
    *,
    frame_fn: FrameFn = evaluate_frame,
    every: int = 1,
    confidence: Confidence | None = None,
    seed: int = 0,
    progress: bool = True,
    gravity: str = "imu",
    deskew: bool = True,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Evaluate every ``every``-th frame of a sequence -> (summary, per-frame records)."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    name = str(getattr(sequence, "name", "sequence"))
    indices = range(0, len(sequence), every)
    frames = []
    from tqdm import tqdm

    bar = tqdm(indices, desc=f"eval {name}", unit="frame", disable=not progress, leave=False)
    n_ok = 0
    for i in bar:
        frame = sequence[i]
        extra = {} if deskew else {"deskew": False}
        rec = frame_fn(predictor, frame, confidence, seed, gravity, **extra)
        if rec["index"] is None:
            rec["index"] = i
        frames.append(rec)
        n_ok += rec["success"]
        bar.set_postfix(sr=f"{n_ok / len(frames):.2f}")
    summary = {"sequence": name, "every": every, "gravity": gravity, **summarize(frames)}
    return summary, frames


# -- confidence calibration ------------------------------------------------------------------------


def calibrate(
    frames_by_seq: Mapping[str, list[dict[str, Any]]], confidence: Confidence | None
) -> tuple[dict[str, Any], Confidence]:
    """Calibration report of the confidence on the evaluated frames (and the model used).

    With a given model (a map package carries one) it is scored on every frame. Without one, a model
    is fitted on the first half of each sequence and scored on the second halves only, so the report
    never scores a model on the frames it was fitted on. Per-frame ``confidence`` is filled in.
    """
    if confidence is not None:
        fit_frames: list[dict[str, Any]] = []
        report_frames = [f for frames in frames_by_seq.values() for f in frames]
        protocol = "model from the map manifest, scored on all evaluated frames"
    else:
        fit_frames, report_frames = [], []
        for frames in frames_by_seq.values():
            half = len(frames) // 2
            fit_frames += frames[:half]
            report_frames += frames[half:]
        confidence = Confidence().fit([f["stats"] for f in fit_frames], [f["success"] for f in fit_frames])
        protocol = "fitted on the first half of each sequence, scored on the second halves"
    for f in fit_frames:
        f["calibration_split"] = "fit"
    for f in report_frames:
        f["calibration_split"] = "report"
    for frames in frames_by_seq.values():
        for f in frames:
            if "pipeline_confidence" in f and protocol.startswith("model from"):
                f["confidence"] = f["pipeline_confidence"]  # the served model of the solver mode that ran
            else:
                f["confidence"] = float(confidence.predict(f["stats"])) if f["solved"] else 0.0
    probs = [f["confidence"] for f in report_frames]
    outcomes = [f["success"] for f in report_frames]
    report = {
        "protocol": protocol,
        "fit_frames": len(fit_frames),
        **metrics.calibration_summary(probs, outcomes),
        "model": confidence.to_dict(),
    }
    return report, confidence


# -- plots -----------------------------------------------------------------------------------------


def plot_error_cdf(frames_by_seq: Mapping[str, list[dict[str, Any]]], path: Path) -> Path:
    """Cumulative distribution of translation and rotation errors per sequence (failures never arrive)."""
    plt = metrics.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, frames in frames_by_seq.items():
        n = max(len(frames), 1)
        for ax, key in zip(axes, ("t_err", "r_err"), strict=True):
            err = np.sort([f[key] for f in frames if f[key] is not None])
            if len(err):
                ax.step(np.maximum(err, 1e-3), np.arange(1, len(err) + 1) / n, where="post", label=name)
    for ax, unit, label in zip(axes, ("m", "deg"), ("translation", "rotation"), strict=True):
        ax.axvline(metrics.SUCCESS_T_M, color="grey", ls="--", lw=1)
        ax.set_xscale("log")
        ax.set_ylim(0, 1)
        ax.set_xlabel(f"{label} error [{unit}]")
        ax.set_ylabel("fraction of frames")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    fig.tight_layout()
    return metrics.save_figure(fig, plt, path)


def plot_trajectory(frames: list[dict[str, Any]], path: Path, title: str = "") -> Path:
    """Top view: ground-truth track, estimated positions coloured by translation error, failures as x."""
    plt = metrics.pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    gt = np.array([np.asarray(f["gt_pose"])[:3, 3] for f in frames]).reshape(-1, 3)
    ax.plot(gt[:, 0], gt[:, 1], "-", color="grey", lw=1, label="ground truth")
    solved = [f for f in frames if f["est_pose"] is not None]
    if solved:
        est = np.array([np.asarray(f["est_pose"])[:3, 3] for f in solved])
        err = np.array([f["t_err"] for f in solved])
        sc = ax.scatter(est[:, 0], est[:, 1], c=np.clip(err, 0, 10), cmap="turbo", s=12, vmin=0, vmax=10)
        fig.colorbar(sc, ax=ax, label="translation error [m] (clipped at 10)")
    failed = [f for f in frames if f["est_pose"] is None]
    if failed:
        fg = np.array([np.asarray(f["gt_pose"])[:3, 3] for f in failed])
        ax.scatter(fg[:, 0], fg[:, 1], marker="x", color="red", s=20, label="no pose")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="best")
    fig.tight_layout()
    return metrics.save_figure(fig, plt, path)


# -- table and the whole run -----------------------------------------------------------------------


def _fmt(x: Any, pct: bool = False) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{100 * x:.1f}%" if pct else f"{x:.2f}"


def results_table(summaries: Mapping[str, Mapping[str, Any]], title: str = "SOAR evaluation"):
    """A rich table with the paper's columns (errors as metres over degrees)."""
    from rich.table import Table

    table = Table(title=title)
    for col in ("seq", "frames", "R@1 5m", "SR 5m,5°", "RTE/RRE", "mean", "median", "solver ms"):
        table.add_column(col, justify="right", overflow="fold")
    for name, s in summaries.items():
        table.add_row(
            name,
            str(s["frames"]),
            _fmt(s["recall_5m"], pct=True),
            _fmt(s["sr"], pct=True),
            f"{_fmt(s['rte_m'])} m\n{_fmt(s['rre_deg'])}°",
            f"{_fmt(s['mean_t_m'])} m\n{_fmt(s['mean_r_deg'])}°",
            f"{_fmt(s['median_t_m'])} m\n{_fmt(s['median_r_deg'])}°",
            _fmt(s.get("solver_ms_p50")),
        )
    return table


def write_json(obj: Any, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe(obj), indent=1, allow_nan=False))
    return path


def run_evaluation(
    predictor: Any,
    sequences: Sequence[Any],
    out_dir: Path,
    *,
    frame_fn: FrameFn = evaluate_frame,
    every: int = 1,
    confidence: Confidence | None = None,
    seed: int = 0,
    progress: bool = True,
    meta: Mapping[str, Any] | None = None,
    gravity: str = "imu",
) -> dict[str, Any]:
    """Evaluate sequences, write summary.json, frames.json and the plots into out_dir; return the summary."""
    out_dir = Path(out_dir)
    summaries: dict[str, dict[str, Any]] = {}
    frames_by_seq: dict[str, list[dict[str, Any]]] = {}
    for seq in sequences:
        s, frames = evaluate_sequence(
            predictor, seq, frame_fn=frame_fn, every=every, seed=seed, progress=progress, gravity=gravity
        )
        name = s["sequence"]
        summaries[name], frames_by_seq[name] = s, frames
    calibration, _ = calibrate(frames_by_seq, confidence)
    plots = {"error_cdf": str(plot_error_cdf(frames_by_seq, out_dir / "error_cdf.png").name)}
    for name, frames in frames_by_seq.items():
        plots[f"trajectory_{name}"] = plot_trajectory(frames, out_dir / f"trajectory_{name}.png", name).name
    report = [f for frames in frames_by_seq.values() for f in frames if f["calibration_split"] == "report"]
    if report:
        probs = [f["confidence"] for f in report]
        outcomes = [f["success"] for f in report]
        plots["reliability"] = metrics.plot_reliability(probs, outcomes, out_dir / "reliability.png").name
    summary = {
        **(meta or {}),
        "every": every,
        "gravity": gravity,
        "sequences": summaries,
        "calibration": calibration,
        "plots": plots,
    }
    write_json(summary, out_dir / "summary.json")
    write_json(frames_by_seq, out_dir / "frames.json")
    return summary
