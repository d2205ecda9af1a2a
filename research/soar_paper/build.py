"""Building a map of the paper's network: train -> export -> calibrate -> evaluate -> package.

Phases (each with its progress line and elapsed time):
  1. train     the whole network on the training sequences, every ``holdout_every``-th frame
               held out (``soar_paper.train``; GPU hours per scene, nothing useful in CPU minutes)
  2. export    ONNX + parity check against torch
  3. calibrate fit the confidence on the held-out training frames, through the exported map
  4. evaluate  the paper's metrics on the test sequences, through the exported map
  5. package   write ``STORE/<map_id>/<version>/`` atomically with the metrics in the manifest

``soar paper export`` runs phases 2-5 for an existing checkpoint. The packages are not served
(``soar.mappkg`` takes cell maps only); ``soar paper eval --map`` evaluates them.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import typer

from soar.buildreport import report
from soar.buildsteps import Phase, flat_metrics, held_out_subsets, is_held_out, sensor_of, split_list


def training_frames(paths: list[Path], holdout_every: int) -> Any:
    """The training sequences' frames without the held-out ones (a ``soar_paper.train`` frame source)."""
    from soar_paper.train import SequenceFrames  # torch: imported only when a build runs

    frames = SequenceFrames(paths)
    frames.index = [(s, i) for s, i in frames.index if not is_held_out(i, holdout_every)]
    if not frames.index:
        raise ValueError(f"no training frames in {[str(p) for p in paths]}")
    return frames


def package_checkpoint(
    ckpt: Any,
    *,
    store: Path,
    map_id: str,
    scene_dir: Path | None,
    calib_seqs: list[str],
    eval_seqs: list[str],
    holdout_every: int,
    eval_every: int,
    out_dir: Path,
    timings: dict[str, float],
    training: dict[str, Any] | None = None,
    version: str | None = None,
    config_name: str = "",
) -> tuple[Path, dict[str, Any]]:
    """Phases export -> calibrate -> evaluate -> package for a loaded checkpoint."""
    from soar.data.sequence import open_sequence
    from soar.evaluate import run_evaluation
    from soar.package import write_map_package
    from soar.pose import Confidence, RansacParams
    from soar_paper.evaluate import correspondence_frame
    from soar_paper.export import export_map
    from soar_paper.maps import NetworkMap

    net = ckpt.build_model()
    sensor: dict[str, Any] = {}  # the draft's; the package gets the data set's sensor below
    with tempfile.TemporaryDirectory() as tmp:
        with Phase(timings, "export"):  # ONNX, checked against torch, in a draft package
            draft_dir, exported = export_map(
                net,
                ckpt.geometry_config,
                ckpt.scene_centre,
                Path(tmp),
                map_id,
                config_name=config_name,
                sensor=sensor,
                training=training or {},
            )
            typer.echo(f"ONNX parity vs torch: max |diff| {exported.parity_max_abs_m:.2e} m", err=True)
        model = NetworkMap(draft_dir)
        frame_fn = correspondence_frame("own", RansacParams())
        confidence = Confidence()
        summary: dict[str, Any] = {"sequences": {}, "calibration": {}}
        if scene_dir is not None:
            sensor = sensor_of(scene_dir, (calib_seqs or eval_seqs)[0])
            with Phase(timings, "calibrate"):
                confidence = _fit_confidence(model, frame_fn, scene_dir, calib_seqs, holdout_every)
            if eval_seqs:  # the paper's metrics through the draft map (reports in OUT/eval)
                with Phase(timings, "evaluate"):
                    seqs = [open_sequence(scene_dir / s) for s in eval_seqs]
                    summary = run_evaluation(
                        model,
                        seqs,
                        out_dir / "eval",
                        frame_fn=frame_fn,
                        every=eval_every,
                        confidence=confidence,
                    )
        with Phase(timings, "package"):
            manifest = _final_manifest(
                model.manifest, confidence, sensor, summary, eval_seqs, eval_every, timings
            )
            path = write_map_package(store, manifest, draft_dir / "model.onnx", version=version)
    return path, summary


def _fit_confidence(
    model: Any, frame_fn: Any, scene_dir: Path, calib_seqs: list[str], holdout_every: int
) -> Any:
    """The confidence fitted on the calibration sequences' held-out frames through the draft map
    (the prior's, unfitted, when there are none)."""
    from soar.evaluate import evaluate_sequence
    from soar.pose import Confidence

    frames: list[dict[str, Any]] = []
    for sub in held_out_subsets([scene_dir / s for s in calib_seqs], holdout_every):
        _, recs = evaluate_sequence(model, sub, frame_fn=frame_fn)
        frames += recs
    if not frames:
        return Confidence()
    confidence = Confidence().fit([f["stats"] for f in frames], [bool(f["success"]) for f in frames])
    ok = sum(f["success"] for f in frames)
    typer.echo(f"confidence fitted on {len(frames)} held-out frames ({ok} successes)", err=True)
    return confidence


def _final_manifest(
    draft: dict[str, Any],
    confidence: Any,
    sensor: dict[str, Any],
    summary: dict[str, Any],
    eval_seqs: list[str],
    eval_every: int,
    timings: dict[str, float],
) -> dict[str, Any]:
    """The draft's manifest with the confidence, the sensor, the metrics and the phase timings so far."""
    manifest = dict(draft)
    manifest["confidence"] = confidence.to_dict()
    manifest["sensor"] = sensor
    manifest["metrics"] = flat_metrics(summary) if summary["sequences"] else {}
    manifest["evaluation"] = {
        "sequences": eval_seqs,
        "every": eval_every,
        "per_sequence": summary["sequences"],
        "calibration_frames": summary.get("calibration", {}).get("fit_frames"),
    }
    manifest["build_seconds"] = dict(timings)
    return manifest


def build_network(
    scene: Path = typer.Option(..., "--scene", help="Scene directory (e.g. data/synth/town)."),
    out: Path = typer.Option(..., "--out", help="Where the map goes: STORE/MAP_ID."),
    train_seqs: str = typer.Option("01,02", help="Training sequences."),
    test_seqs: str = typer.Option("03,04", help="Test sequences for the metrics in the manifest."),
    config: str = typer.Option("cpu", help="Network configuration: cpu, cpu-ctx or paper."),
    minutes: float = typer.Option(20.0, help="Training time budget (a cap with --steps)."),
    steps: int = typer.Option(None, help="Training steps."),
    holdout_every: int = typer.Option(10, help="Hold out every k-th training frame for the confidence."),
    eval_every: int = typer.Option(1, help="Evaluate every n-th test frame."),
    work: Path = typer.Option(None, help="Checkpoints and reports (default runs/MAP_ID)."),
    resume: bool = typer.Option(False, help="Continue the training in the working directory."),
    seed: int = typer.Option(0),
) -> None:
    """Train, export, calibrate and evaluate a map of the paper's network (GPU hours per scene)."""
    from soar.package import validate_map_id
    from soar_paper.nn.checkpoint import load_checkpoint
    from soar_paper.nn.config import named_config
    from soar_paper.train import TrainOptions, train

    store, map_id = out.parent, validate_map_id(out.name)
    work = work or Path("runs") / map_id
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    source = training_frames([scene / s for s in split_list(train_seqs)], holdout_every)
    model_cfg, geom_cfg = named_config(config)
    with Phase(timings, "train"):
        opts = TrainOptions(steps=steps, minutes=minutes, seed=seed, cache_dir=str(work / "cache"))
        train(source, model_cfg, geom_cfg, opts, work, resume=resume)
    ckpt = load_checkpoint(work / "last.pt")
    training = {
        "scene": scene.name,
        "sequences": split_list(train_seqs),
        "frames": len(source),
        "holdout_every": holdout_every,
        "steps": ckpt.step,
        "config": config,
    }
    path, summary = package_checkpoint(
        ckpt,
        store=store,
        map_id=map_id,
        scene_dir=scene,
        calib_seqs=split_list(train_seqs),
        eval_seqs=split_list(test_seqs),
        holdout_every=holdout_every,
        eval_every=eval_every,
        out_dir=work,
        timings=timings,
        training=training,
        config_name=config,
    )
    report(path, summary, timings, time.perf_counter() - t0)


def export_cmd(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="A checkpoint written by soar train."),
    store: Path = typer.Option(Path("maps"), help="Map store."),
    map_id: str = typer.Option(..., "--map-id"),
    data: Path = typer.Option(None, help="Scene directory: fit the confidence and measure the metrics."),
    calib_seqs: str = typer.Option("01,02", help="Sequences whose held-out frames fit the confidence."),
    holdout_every: int = typer.Option(10, help="The held-out stride used in training."),
    eval_seqs: str = typer.Option("03,04", help="Test sequences for the metrics in the manifest."),
    eval_every: int = typer.Option(1),
    config_name: str = typer.Option("", "--config", help="Configuration name recorded in the manifest."),
    version: str = typer.Option(None, help="Version name (default: a UTC timestamp)."),
) -> None:
    """Export a network checkpoint to a map package (ONNX + manifest), with metrics when --data is given."""
    from soar.package import validate_map_id
    from soar_paper.nn.checkpoint import load_checkpoint

    t0 = time.perf_counter()
    ckpt = load_checkpoint(checkpoint)
    timings: dict[str, float] = {}
    path, summary = package_checkpoint(
        ckpt,
        store=store,
        map_id=validate_map_id(map_id),
        scene_dir=data,
        calib_seqs=split_list(calib_seqs),
        eval_seqs=split_list(eval_seqs) if data else [],
        holdout_every=holdout_every,
        eval_every=eval_every,
        out_dir=checkpoint.parent,
        timings=timings,
        training=dict(ckpt.extra.get("training", {}), steps=ckpt.step),
        version=version,
        config_name=config_name or str(ckpt.extra.get("config", "")),
    )
    report(path, summary, timings, time.perf_counter() - t0)
