"""The default map build: raw flights -> descriptors -> cell head -> served map package.

Phases (each with its progress bar and elapsed time):
  1. descriptors  the training frames (every ``holdout_every``-th held out) through the one
                  descriptor step, levelled with their IMU gravity, with augmented copies
  2. head         world cells from the training scene coordinates; the head on the rows
  3. surface      the compact surface layer of the training frames' points (refinement)
  4. export       ONNX + parity against torch, as a draft map package
  5. calibrate    confidence fitted on the held-out frames through the exported map: 4-DoF
                  with the IMU's gravity, and 6-DoF (no gravity) on a subset
  6. evaluate     the paper's metrics on the test sequences through the exported map
  7. package      ``STORE/<map_id>/<version>/`` written atomically, metrics in the manifest
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from soar.cellmap.head import HeadConfig, HeadTraining
from soar.cellmap.track_calibration import calibrate_tracking
from soar.geometry.descriptors import DescriptorConfig
from soar.pose import RansacParams
from soar.pose.ransac4 import Ransac4Params
from soar.pose.refine import RefineParams
from soar.pose.tracking import TrackingParams

METHOD = "cells"
# The voxel a client may reduce a scan to before sending (the descriptors' finest voxel is 2 m;
# scan-gravity estimation wants a few points per 6 m patch).
CLIENT_VOXEL = 0.5
# The gravity-free route: 6-DoF RANSAC over every candidate, with the 4-DoF threshold.
RANSAC_6DOF = RansacParams(inlier_threshold=2.0, max_iterations=20_000, min_inliers=8)
# The large-map head layout (large_head): above LARGE_MAP_CELLS cells, one code of
# LARGE_CELL_DIM numbers a cell and LARGE_SAMPLED_CELLS cells drawn per training step.
# 2,500 lies between the 320 m scenes (1,250-1,370 cells, built and benchmarked with rows)
# and a 640 m one (3,556); the measurements behind it are in docs/scale.md.
LARGE_MAP_CELLS = 2500
LARGE_CELL_DIM = 128
LARGE_SAMPLED_CELLS = 2048


@dataclass
class CellBuildOptions:
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)
    cell_size: float = 12.0
    copies: int = 2  # descriptor passes: one clean, one augmented (`soar map build --augment-copies`)
    head: HeadConfig = field(default_factory=HeadConfig)
    training: HeadTraining = field(default_factory=HeadTraining)
    ransac4: Ransac4Params = field(default_factory=Ransac4Params)
    holdout_every: int = 10
    eval_every: int = 1
    calib_6dof_frames: int = 24
    # Perturbed copies of each calibration frame. Three made the confidence sharper on a real later
    # walk (bench/real.py) but answered a wrong pose LOCALIZED under strong scene change: one.
    calib_perturbed_copies: int = 1
    surface_voxel: float = 1.0  # 0 = no surface layer (no refinement)
    seed: int = 0
    # Only the frames flown over this box (xmin, ymin, xmax, ymax; world metres): a tile's build.
    region: tuple[float, float, float, float] | None = None
    # Above this many cells the head trains as cell codes with sampled softmax (large_head);
    # 0 keeps ``head`` and ``training`` as given whatever the size (an explicit layout).
    large_map_cells: int = LARGE_MAP_CELLS


def large_head(opts: CellBuildOptions, cells: int) -> tuple[HeadConfig, HeadTraining]:
    """The head layout a map of ``cells`` cells trains with (docs/scale.md, "The head at scale").

    Up to ``opts.large_map_cells`` (the 320 m scenes have 1,250-1,370) the head keeps a classifier
    row and an embedding of the width per cell and scores every cell per step, as every map so
    far. Above it, the per-cell rows would dominate both the package (769 numbers a cell) and a
    training step (the classifier's product is 78 % of a step at 6,000 cells), so the head keeps
    one code of LARGE_CELL_DIM numbers a cell and each step scores the batch's cells plus
    LARGE_SAMPLED_CELLS drawn ones: a step then costs about the same at any size.
    """
    chosen = opts.head.cell_dim > 0 or opts.training.sampled_cells > 0  # a layout given: kept
    if chosen or opts.large_map_cells <= 0 or cells <= opts.large_map_cells:
        return opts.head, opts.training
    return (
        replace(opts.head, cell_dim=LARGE_CELL_DIM),
        replace(opts.training, sampled_cells=LARGE_SAMPLED_CELLS),
    )


def _in_region(pose: np.ndarray, region: tuple[float, float, float, float] | None) -> bool:
    if region is None:
        return True
    x, y = float(pose[0, 3]), float(pose[1, 3])
    return region[0] <= x < region[2] and region[1] <= y < region[3]


def _frames(
    paths: list[Path],
    holdout_every: int,
    held_out: bool,
    region: tuple[float, float, float, float] | None = None,
) -> list[Any]:
    from soar.buildsteps import is_held_out
    from soar.data.sequence import open_sequence

    out = []
    for p in paths:
        seq = open_sequence(p)
        out += [
            seq[i]
            for i in range(len(seq))
            if is_held_out(i, holdout_every) == held_out and _in_region(seq.poses[i], region)
        ]
    return out


def build_cell_map(
    scene: Path,
    store: Path,
    map_id: str,
    train_seqs: list[str],
    test_seqs: list[str],
    opts: CellBuildOptions,
    work: Path,
    load: Callable[[Path], Any],
) -> tuple[Path, dict[str, Any], dict[str, float]]:
    """Build, evaluate and write one map; returns (version dir, evaluation summary, phase timings).

    ``load`` opens the exported draft package as the service would (``soar.mappkg.load_map``):
    calibration and evaluation run through it. It is passed in, not imported, so that map
    building stays below the serving loader in the import layers.
    """
    import torch

    from soar.buildsteps import Phase, sensor_of
    from soar.data.sequence import open_sequence
    from soar.evaluate import run_evaluation
    from soar.package import write_map_package

    timings: dict[str, float] = {}
    work.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(opts.seed)
    train_paths = [scene / s for s in train_seqs]
    with Phase(timings, "descriptors"):
        frames, rows = _training_rows(train_paths, opts)
    with Phase(timings, "head"):
        head, centre, training = _train_cells(rows, opts)
    training = {"scene": scene.name, "sequences": train_seqs, "frames": len(frames), **training}
    with tempfile.TemporaryDirectory() as tmp:
        extra: dict[str, Path] = {}
        if opts.surface_voxel > 0:
            with Phase(timings, "surface"):
                extra[SURFACE_FILE] = _surface_file(frames, centre, opts.surface_voxel, Path(tmp), training)
        with Phase(timings, "export"):
            sensor = sensor_of(scene, train_seqs[0])
            draft = _export_draft(head, centre, rows, opts, map_id, sensor, training, extra, Path(tmp))
            model = load(draft)
        with Phase(timings, "calibrate"):
            calibration = calibrate_cells(model, train_paths, opts)
            held = _frames(train_paths, opts.holdout_every, held_out=True, region=opts.region)
            decoys = [_decoy(f) for f in held]
            track_conf, track_report = calibrate_tracking(model, held, decoys, opts.seed)
            calibration[2]["tracking"] = track_report
            _warn_if_weak(calibration[2]["imu"])
            # the evaluation below reports the statuses the package will serve, not the draft's prior
            model.use_confidence(calibration[0], calibration[1], calibration[3], track_conf)
        # The paper's metrics on the test sequences through the exported map, levelled with the IMU's
        # gravity (an empty summary, and no evaluate phase, without test sequences).
        summary: dict[str, Any] = {"sequences": {}, "calibration": {}}
        if test_seqs:
            with Phase(timings, "evaluate"):
                seqs = [open_sequence(scene / s) for s in test_seqs]
                summary = run_evaluation(
                    model,
                    seqs,
                    work / "eval",
                    every=opts.eval_every,
                    confidence=calibration[0],
                    gravity="imu",
                )
        with Phase(timings, "package"):
            manifest = _final_manifest(model.manifest, calibration, summary, test_seqs, opts, timings)
            manifest["confidence_tracking"] = track_conf.to_dict()  # soar.cellmap.track_calibration
            extra = {name: draft / name for name in manifest.get("files", {})}
            path = write_map_package(store, manifest, draft / "model.onnx", extra_files=extra)
    return path, summary, timings


def _warn_if_weak(report: dict[str, Any], share: float = 0.8) -> None:
    """A map whose own held-out frames mostly fail is too sparse to be trusted: say so (a one-pass
    drive with keyframes 8 m apart localized 7 of 16 and answered wrong poses LOCALIZED)."""
    import typer

    if report["frames"] and report["successes"] < share * report["frames"]:
        typer.echo(
            f"warning: only {report['successes']} of {report['frames']} held-out frames localize with this "
            "map: it is too sparse to trust its LOCALIZED answers; map with denser frames",
            err=True,
        )


def _training_rows(train_paths: list[Path], opts: CellBuildOptions) -> tuple[list[Any], Any]:
    """The training frames (held-out ones and those outside ``opts.region`` left out) and their
    descriptor rows, augmented copies included."""
    from soar.cellmap.dataset import extract_rows

    frames = _frames(train_paths, opts.holdout_every, held_out=False, region=opts.region)
    if not frames:
        raise ValueError(f"no training frames in {[str(p) for p in train_paths]}")
    return frames, extract_rows(frames, opts.descriptors, copies=opts.copies, seed=opts.seed)


def _surface_file(
    frames: list[Any], centre: np.ndarray, voxel: float, tmp: Path, training: dict[str, Any]
) -> Path:
    """The surface layer written under ``tmp``; its size goes into the training record (``training``
    is updated in place, before the draft's manifest is written from it)."""
    layer = surface_of(frames, centre, voxel)
    path = layer.save(tmp / SURFACE_FILE)
    training["surface"] = {"voxels": len(layer), "voxel_m": layer.voxel, "bytes": layer.nbytes()}
    return path


def _final_manifest(
    draft: dict[str, Any],
    calibration: tuple[Any, Any, dict[str, Any], float],
    summary: dict[str, Any],
    test_seqs: list[str],
    opts: CellBuildOptions,
    timings: dict[str, float],
) -> dict[str, Any]:
    """The draft's manifest with the calibration (``calibrate_cells``), the metrics and the phase
    timings so far."""
    from soar.buildsteps import flat_metrics

    conf4, conf6, calib, threshold = calibration
    manifest = dict(draft)
    manifest["confidence"] = conf4.to_dict()
    manifest["confidence_6dof"] = conf6.to_dict()
    manifest["calibration"] = calib
    manifest["confidence_threshold"] = threshold  # soar.pose.confidence.choose_threshold
    manifest["metrics"] = flat_metrics(summary) if summary["sequences"] else {}
    manifest["evaluation"] = {
        "sequences": test_seqs,
        "every": opts.eval_every,
        "gravity": "imu",
        "per_sequence": summary["sequences"],
    }
    manifest["build_seconds"] = dict(timings)
    return manifest


def _train_cells(rows: Any, opts: CellBuildOptions) -> tuple[Any, np.ndarray, dict[str, Any]]:
    """World cells from the rows' scene coordinates and the head trained on them:
    (head, scene centre, the training record)."""
    import torch

    from soar.cellmap.cells import CellGrid
    from soar.cellmap.head import CellHead, topk_hit_rate, train_head

    centre = rows.world.mean(axis=0)
    rel = rows.world - centre
    grid = CellGrid.fit(rel, opts.cell_size)
    classes = grid.classify(rel)
    offsets = grid.offsets(rel, classes)
    mean, std = rows.features.mean(axis=0), rows.features.std(axis=0) + 1e-3
    head_cfg, training = large_head(opts, grid.num_classes)
    torch.manual_seed(training.seed)  # the initial weights: part of what the seed fixes
    head = CellHead(opts.descriptors.dim, grid.num_classes, grid.ref, grid.size, mean, std, head_cfg)
    fit = train_head(rows.features, classes, offsets, head, training)
    if fit["cut_short"]:
        import typer

        typer.secho(
            f"warning: the head trained {fit['steps']} of {fit['steps_planned']} steps before its "
            f"{training.max_minutes:g}-minute cap; the manifest records it (training.fit.cut_short)",
            fg=typer.colors.YELLOW,
            err=True,
        )
    fit["train_hit"] = topk_hit_rate(head, rows.features[::10], classes[::10])
    record = {
        "method": METHOD,
        "rows": len(rows),
        "copies": opts.copies,
        "holdout_every": opts.holdout_every,
        "cells": grid.num_classes,
        "cell_size_m": grid.size,
        "head": head_cfg.to_dict(),
        "schedule": {**training.to_dict(), "steps": fit["steps_planned"]},  # 0 resolved: steps_for
        "large_map_cells": opts.large_map_cells,
        "fit": fit,
    }
    return head, centre, record


def _export_draft(
    head: Any,
    centre: np.ndarray,
    rows: Any,
    opts: CellBuildOptions,
    map_id: str,
    sensor: dict[str, Any],
    training: dict[str, Any],
    extra: dict[str, Path],
    tmp: Path,
) -> Path:
    """ONNX export checked against torch on real descriptors, as a draft package (its directory)."""
    import typer

    from soar.cellmap.export import export_head, parity
    from soar.package import write_map_package

    onnx_path = export_head(head, tmp / "model.onnx")
    par = parity(head, onnx_path, rows.features[: 4 * opts.descriptors.max_anchors])
    typer.echo(
        f"ONNX parity vs torch: max |diff| {par['xyz_max_abs_m']:.2e} m on "
        f"{100 * par['rows_equal']:.2f} % of anchors (the rest: near-tied cells ordered differently)",
        err=True,
    )
    manifest = cell_manifest(map_id, head, centre, opts, sensor, training, par)
    if extra:
        manifest["surface"] = SURFACE_FILE
    draft = write_map_package(tmp / "store", manifest, onnx_path, extra_files=extra)
    return draft


SURFACE_FILE = "surface.npz"


def surface_of(frames: list[Any], centre: np.ndarray, voxel: float) -> Any:
    """The surface layer of the frames' points in the world (relative to the scene centre)."""
    from soar.geometry.surface import build_surface

    pts = [f.points @ f.pose[:3, :3].T + (f.pose[:3, 3] - centre) for f in frames]
    return build_surface(np.concatenate(pts), voxel)


def cell_manifest(
    map_id: str,
    head: Any,
    centre: np.ndarray,
    opts: CellBuildOptions,
    sensor: dict[str, Any],
    training: dict[str, Any],
    par: dict[str, float],
) -> dict[str, Any]:
    from datetime import UTC, datetime

    from soar.cellmap.export import OPSET
    from soar.package import SCHEMA_VERSION
    from soar.pipeline import INPUT, OUTPUTS
    from soar.pose import Confidence

    return {
        "schema_version": SCHEMA_VERSION,
        "map_id": map_id,
        "version": "",
        "method": METHOD,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "model": {
            "file": "model.onnx",
            "sha256": "",
            "config": "cells",
            "parameters": int(sum(p.numel() for p in head.parameters())),
            "inputs": [INPUT],
            "outputs": list(OUTPUTS),
            "opset": OPSET,
            "parity": par,
        },
        "geometry": {"voxel_size": CLIENT_VOXEL},
        "descriptors": opts.descriptors.to_dict(),
        "scene_centre": [float(c) for c in np.asarray(centre, dtype=np.float64)],
        "ransac4": opts.ransac4.to_dict(),
        "ransac": RANSAC_6DOF.to_dict(),
        "refine": RefineParams().to_dict(),
        "tracking": TrackingParams().to_dict(),
        "confidence": Confidence().to_dict(),
        "confidence_6dof": Confidence().to_dict(),
        "sensor": sensor,
        "limits": {"min_points": 100, "max_points": 400_000},
        "training": training,
        "metrics": {},
    }


def _decoy(frame: Any) -> Any:
    """A held-out frame mirrored left-right: the same descriptors (they see only r and dz), the
    same cells, but no rigid motion puts it onto the map, so any pose found for it is wrong."""
    from soar.data.perturb import PerturbedFrame

    flip = np.array([1.0, -1.0, 1.0])
    g = getattr(frame, "gravity", None)
    return PerturbedFrame(
        frame.points * flip.astype(np.float32),
        frame.pose,
        None if g is None else np.asarray(g) * flip,
        float(getattr(frame, "gravity_sigma_deg", 1.0)),
        int(getattr(frame, "index", 0)),
    )


def calibrate_cells(
    model: Any, train_paths: list[Path], opts: CellBuildOptions
) -> tuple[Any, Any, dict[str, Any], float]:
    """Confidence models (4-DoF with IMU gravity, 6-DoF without) on the held-out training frames:
    (conf4, conf6, report, the confidence threshold for the manifest).

    Held-out frames of a map's own flights nearly all succeed, which would leave a constant
    confidence; mirrored copies of them (``_decoy``) add what a wrong pose's statistics look like,
    and perturbed copies (soar.data.perturb: IMU error, changed objects, an undeskewed sweep, a
    sparser sensor) what the world does to a map after it is built.
    """
    from soar.pose.confidence import choose_threshold

    held = _frames(train_paths, opts.holdout_every, held_out=True, region=opts.region)
    report: dict[str, Any] = {}
    models = []
    scored: list[tuple[float, bool]] = []
    for gravity, frames in (("imu", held), ("none", held[:: max(1, len(held) // opts.calib_6dof_frames)])):
        conf, report[gravity], route_scored = _calibrate_route(model, frames, gravity, opts)
        scored += route_scored
        models.append(conf)
    probs, outcomes = zip(*scored, strict=True) if scored else ((), ())
    return models[0], models[1], report, choose_threshold(probs, outcomes)


def _calibration_records(
    model: Any, frames: list[Any], gravity: str, opts: CellBuildOptions
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[dict[str, Any]]]:
    """Evaluation records of the frames, of ``calib_perturbed_copies`` perturbed copies of each and
    of their mirrored decoys (each marked a failure): (clean, perturbed, decoys)."""
    from soar.data.perturb import perturb
    from soar.evaluate import evaluate_frame

    clean = [evaluate_frame(model, f, seed=opts.seed, gravity=gravity) for f in frames]
    # Perturbed copies (IMU error, removed and added objects, an undeskewed sweep, a sparser
    # sensor; their own seed, the same for each route): what the world does to a map after it is built.
    rng = np.random.default_rng([opts.seed, 0xCA1])
    perturbed = [
        evaluate_frame(model, perturb(f, rng), seed=opts.seed, gravity=gravity)
        for f in frames
        for _ in range(opts.calib_perturbed_copies)
    ]
    decoys = [evaluate_frame(model, _decoy(f), seed=opts.seed, gravity=gravity) for f in frames]
    for d in decoys:
        d["success"] = False  # no pose of a mirrored scan is right
    return clean, perturbed, decoys


def _calibrate_route(
    model: Any, frames: list[Any], gravity: str, opts: CellBuildOptions
) -> tuple[Any, dict[str, Any], list[tuple[float, bool]]]:
    """One gravity route's confidence, fitted on its records (``_calibration_records``): (the model,
    its report, (confidence, success) of every record for the threshold; 0 where unsolved)."""
    import typer

    from soar.pose import Confidence

    clean, perturbed, decoys = _calibration_records(model, frames, gravity, opts)
    conf = Confidence()
    both = clean + perturbed + decoys
    if both:
        conf.fit_auto([r["stats"] for r in both], [bool(r["success"]) for r in both])
    ok = sum(r["success"] for r in clean)
    solved_decoys = sum(bool(d["solved"]) for d in decoys)
    typer.echo(
        f"confidence ({gravity}) fitted on {len(frames)} held-out frames ({ok} successes), "
        f"{len(perturbed)} perturbed copies and "
        f"{len(decoys)} mirrored decoys ({solved_decoys} solved, all wrong)",
        err=True,
    )
    conf_all = conf.predict_many([r["stats"] for r in both])
    scored = [
        (float(c) if r["solved"] else 0.0, bool(r["success"])) for c, r in zip(conf_all, both, strict=True)
    ]
    report = {
        "frames": len(frames),
        "perturbed": len(perturbed),
        "perturbed_successes": int(sum(r["success"] for r in perturbed)),
        "successes": int(ok),
        "decoys": len(decoys),
        "decoys_solved": int(solved_decoys),
        "model": conf.kind,
    }
    return conf, report, scored
