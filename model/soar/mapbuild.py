"""`soar map build` and `soar export`: from training flights to an evaluated, servable map.

The default method (`cells`) runs ``soar.cellmap.build``. For the paper's network, phases
(each with its progress bar and elapsed time):
  1. train     ``--method full``: the whole network on the training sequences, every
               ``holdout_every``-th frame held out; ``--method fast``: the shared encoder's
               features of those frames into a buffer (``features``), then only the regression
               head on the buffer (``head``), assembled into the same kind of checkpoint
  2. export    ONNX + parity check against torch
  3. calibrate fit the confidence on the held-out training frames, through the exported map
  4. evaluate  the paper's metrics on the test sequences, through the exported map
  5. package   write ``STORE/<map_id>/<version>/`` atomically with the metrics in the manifest

``soar export`` runs phases 2-5 for an existing checkpoint.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import typer

from soar.buildsteps import (
    Phase,
    flat_metrics,
    held_out_subsets,
    sensor_of,
    training_frames,
)

# -- the pipeline ----------------------------------------------------------------------------------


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
    from soar.evaluate import evaluate_sequence, run_evaluation
    from soar.export import export_map
    from soar.mappkg import load_map, write_map_package
    from soar.pose import Confidence, RansacParams

    net = ckpt.build_model()
    sensor = {}
    params = RansacParams()
    with tempfile.TemporaryDirectory() as tmp:
        with Phase(timings, "export"):
            draft_dir, result = export_map(
                net,
                ckpt.geometry_config,
                ckpt.scene_centre,
                Path(tmp),
                map_id,
                config_name=config_name,
                sensor=sensor,
                training=training or {},
            )
            typer.echo(f"ONNX parity vs torch: max |diff| {result.parity_max_abs_m:.2e} m", err=True)
        model = load_map(draft_dir)
        confidence = Confidence()
        summary: dict[str, Any] = {"sequences": {}, "calibration": {}}
        if scene_dir is not None:
            sensor = sensor_of(scene_dir, (calib_seqs or eval_seqs)[0])
            with Phase(timings, "calibrate"):
                frames: list[dict[str, Any]] = []
                subsets = held_out_subsets([scene_dir / s for s in calib_seqs], holdout_every)
                for sub in subsets:
                    _, recs = evaluate_sequence(model, sub, params)
                    frames += recs
                if frames:
                    confidence = Confidence().fit(
                        [f["stats"] for f in frames], [bool(f["success"]) for f in frames]
                    )
                    ok = sum(f["success"] for f in frames)
                    typer.echo(
                        f"confidence fitted on {len(frames)} held-out frames ({ok} successes)", err=True
                    )
            if eval_seqs:
                with Phase(timings, "evaluate"):
                    seqs = [open_sequence(scene_dir / s) for s in eval_seqs]
                    summary = run_evaluation(
                        model, seqs, out_dir / "eval", params, every=eval_every, confidence=confidence
                    )
        with Phase(timings, "package"):
            manifest = dict(model.manifest)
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
            path = write_map_package(store, manifest, draft_dir / "model.onnx", version=version)
    return path, summary


def _split(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def build_cmd(
    scene: Path = typer.Option(None, "--scene", help="Scene directory (e.g. data/synth/town)."),
    out: Path = typer.Option(..., "--out", help="Where the map goes: STORE/MAP_ID."),
    survey: Path = typer.Option(
        None,
        "--survey",
        help="Instead of --scene: a survey tile (LAS/LAZ/PLY/PCD); flights are simulated over it.",
    ),
    survey_units: str = typer.Option("auto", "--survey-units", help="With --survey: auto, m, ft or us-ft."),
    train_seqs: str = typer.Option("01,02", help="Training sequences."),
    test_seqs: str = typer.Option("03,04", help="Test sequences for the metrics in the manifest."),
    config: str = typer.Option("cpu", help="Network configuration: cpu, cpu-ctx or paper."),
    minutes: float = typer.Option(
        None, help="Training time budget (default: cells 4 min for the head, full 20 min)."
    ),
    steps: int = typer.Option(None, help="Training steps (with or instead of --minutes)."),
    holdout_every: int = typer.Option(10, help="Hold out every k-th training frame for the confidence."),
    eval_every: int = typer.Option(1, help="Evaluate every n-th test frame."),
    work: Path = typer.Option(None, help="Checkpoints and reports (default runs/MAP_ID)."),
    resume: bool = typer.Option(False, help="Continue the training in the working directory."),
    seed: int = typer.Option(0),
    method: str = typer.Option(
        "cells",
        help="cells: levelled descriptors + world-cell head (CPU minutes); full: the paper's network "
        "(GPU hours); fast: shared encoder + regression head.",
    ),
    cell_size: float = typer.Option(12.0, help="cells: world cell size in metres."),
    copies_cells: int = typer.Option(
        2, "--augment-copies", help="cells: descriptor passes (clean + augmented)."
    ),
    encoder: str = typer.Option(
        None, help="fast: encoder file (default: the shipped one), or random / random-xyz (baselines)."
    ),
    copies: int = typer.Option(1, help="fast: buffer passes over the frames (clean + augmented)."),
    head_steps: int = typer.Option(1500, help="fast: head training steps."),
    head_width: int = typer.Option(256, help="fast: head width."),
    head_layers: int = typer.Option(3, help="fast: head layers."),
) -> None:
    """Train, export, calibrate and evaluate a map from a scene's flights, in one command."""
    from soar.mappkg import validate_map_id
    from soar.nn.checkpoint import load_checkpoint
    from soar.nn.config import named_config
    from soar.train import TrainOptions, train

    store, map_id = out.parent, validate_map_id(out.name)
    work = work or Path("runs") / map_id
    if (scene is None) == (survey is None):
        raise typer.BadParameter("give exactly one of --scene and --survey")
    if survey is not None:
        scene = survey_flights(survey, survey_units, work, seed)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if method not in ("cells", "full", "fast"):
        raise typer.BadParameter(f"method must be cells, full or fast, got {method!r}")
    if method == "cells":
        _build_cells(
            scene,
            store,
            map_id,
            train_seqs,
            test_seqs,
            minutes,
            cell_size,
            copies_cells,
            holdout_every,
            eval_every,
            seed,
            work,
            t0,
        )
        return
    minutes = 20.0 if minutes is None else minutes
    source = training_frames([scene / s for s in _split(train_seqs)], holdout_every)
    if method == "fast":
        ckpt, extra = _fast_checkpoint(
            source, encoder, copies, head_steps, head_width, head_layers, seed, work, timings
        )
        config = "cpu-fast"
    else:
        model_cfg, geom_cfg = named_config(config)
        with Phase(timings, "train"):
            opts = TrainOptions(steps=steps, minutes=minutes, seed=seed, cache_dir=str(work / "cache"))
            train(source, model_cfg, geom_cfg, opts, work, resume=resume)
        ckpt, extra = load_checkpoint(work / "last.pt"), {}
    training = {
        "scene": scene.name,
        "sequences": _split(train_seqs),
        "frames": len(source),
        "holdout_every": holdout_every,
        "steps": ckpt.step,
        "config": config,
        **extra,
    }
    path, summary = package_checkpoint(
        ckpt,
        store=store,
        map_id=map_id,
        scene_dir=scene,
        calib_seqs=_split(train_seqs),
        eval_seqs=_split(test_seqs),
        holdout_every=holdout_every,
        eval_every=eval_every,
        out_dir=work,
        timings=timings,
        training=training,
        config_name=config,
    )
    _report(path, summary, timings, time.perf_counter() - t0)


def survey_flights(survey: Path, units: str, work: Path, seed: int) -> Path:
    """`--survey`: the benchmark's flights simulated over a survey tile, under WORK/survey."""
    from soar.data.survey import synth_survey
    from soar.data.synth import SynthConfig

    try:
        summary = synth_survey(survey, work / "survey", SynthConfig(scenes=(), seed=seed), units=units)
    except (ValueError, OSError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--survey") from None
    typer.echo(
        f"survey {survey.name}: {summary['triangles']} triangles, flights in {summary['path']}", err=True
    )
    return Path(summary["path"])


def _build_cells(
    scene: Path,
    store: Path,
    map_id: str,
    train_seqs: str,
    test_seqs: str,
    minutes: float | None,
    cell_size: float,
    copies: int,
    holdout_every: int,
    eval_every: int,
    seed: int,
    work: Path,
    t0: float,
) -> None:
    from soar.cellmap.build import CellBuildOptions, build_cell_map
    from soar.cellmap.head import HeadTraining
    from soar.data.sequence import DatasetError

    opts = CellBuildOptions(
        cell_size=cell_size,
        copies=copies,
        training=HeadTraining(minutes=4.0 if minutes is None else minutes, seed=seed),
        holdout_every=holdout_every,
        eval_every=eval_every,
        seed=seed,
    )
    try:
        path, summary, timings = build_cell_map(
            scene, store, map_id, _split(train_seqs), _split(test_seqs), opts, work
        )
    except (ValueError, FileNotFoundError, DatasetError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    _report(path, summary, timings, time.perf_counter() - t0)


def _fast_checkpoint(
    source: Any,
    encoder: str | None,
    copies: int,
    head_steps: int,
    head_width: int,
    head_layers: int,
    seed: int,
    work: Path,
    timings: dict[str, float],
) -> tuple[Any, dict[str, Any]]:
    """The fast path's checkpoint (also written to ``work/fast.pt`` for ``soar export``)."""
    from soar.fastmap.build import FastOptions, build_fast_checkpoint
    from soar.fastmap.head import HeadOptions
    from soar.nn.checkpoint import save_checkpoint

    try:
        head = HeadOptions(width=head_width, layers=head_layers, steps=head_steps, seed=seed)
        opts = FastOptions(encoder=encoder, copies=copies, head=head, seed=seed)
        ckpt, summary = build_fast_checkpoint(source, opts, work, timings)
    except (ValueError, FileNotFoundError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    save_checkpoint(work / "fast.pt", ckpt)
    return ckpt, summary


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
    """Export a checkpoint to a map package (ONNX + manifest), with metrics when --data is given."""
    from soar.mappkg import validate_map_id
    from soar.nn.checkpoint import load_checkpoint

    t0 = time.perf_counter()
    ckpt = load_checkpoint(checkpoint)
    timings: dict[str, float] = {}
    path, summary = package_checkpoint(
        ckpt,
        store=store,
        map_id=validate_map_id(map_id),
        scene_dir=data,
        calib_seqs=_split(calib_seqs),
        eval_seqs=_split(eval_seqs) if data else [],
        holdout_every=holdout_every,
        eval_every=eval_every,
        out_dir=checkpoint.parent,
        timings=timings,
        training=dict(ckpt.extra.get("training", {}), steps=ckpt.step),
        version=version,
        config_name=config_name or str(ckpt.extra.get("config", "")),
    )
    _report(path, summary, timings, time.perf_counter() - t0)


def _report(path: Path, summary: dict[str, Any], timings: dict[str, float], total: float) -> None:
    if summary.get("sequences"):
        from rich.console import Console

        from soar.evaluate import results_table

        Console(stderr=True).print(results_table(summary["sequences"], title=f"map {path.parent.name}"))
    phases = ", ".join(f"{k} {v:.0f} s" for k, v in timings.items())
    typer.echo(f"wrote {path} in {total:.0f} s ({phases})")
