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
from dataclasses import dataclass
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
    scene: Path = typer.Option(..., "--scene", help="Scene directory (e.g. data/synth/town)."),
    out: Path = typer.Option(..., "--out", help="Where the map goes: STORE/MAP_ID."),
    train_seqs: str = typer.Option("01,02", help="Training sequences."),
    test_seqs: str = typer.Option("03,04", help="Test sequences for the metrics in the manifest."),
    config: str = typer.Option("cpu", help="Network configuration: cpu, cpu-ctx or paper."),
    minutes: float = typer.Option(
        None,
        help="cells: a safety cap on the head's training time (default 60 min; a build it cuts short "
        "says so); full: the training time budget (default 20 min).",
    ),
    steps: int = typer.Option(
        None, help="Training steps (cells: default 6000, the same on any machine; full: with --minutes)."
    ),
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
    cell_dim: int = typer.Option(
        0, help="cells: numbers per cell code (0: a classifier row and an embedding of the width per cell)."
    ),
    sampled_cells: int = typer.Option(
        0, help="cells: cells scored per training step besides the batch's own (0: every cell)."
    ),
    tile_size: float = typer.Option(
        0.0, help="cells: build a tiled map of tiles this many metres wide (0: one map)."
    ),
    tile_overlap: float = typer.Option(100.0, help="cells, tiled: training reaches this far past a tile."),
    workers: int = typer.Option(1, help="cells, tiled: tiles built at once (local processes)."),
    tile_index: int = typer.Option(
        None,
        help="cells, tiled: build only this tile into --staging (one pod of an Indexed Job); the "
        "caller that finds every tile staged assembles the map.",
    ),
    staging: Path = typer.Option(None, help="cells, tiled: where tiles are staged (default WORK/tiles)."),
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
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if method not in ("cells", "full", "fast"):
        raise typer.BadParameter(f"method must be cells, full or fast, got {method!r}")
    if method == "cells" and (tile_size > 0 or tile_index is not None):
        tiling = _Tiling(tile_size, tile_overlap, workers, tile_index, staging or work / "tiles")
        opts = _cell_options(minutes, steps, cell_size, copies_cells, holdout_every, eval_every, seed)
        _head_layout(opts, cell_dim, sampled_cells)
        _build_tiled(scene, store, map_id, _split(train_seqs), _split(test_seqs), opts, work, tiling, t0)
        return
    if method == "cells":
        _build_cells(
            scene,
            store,
            map_id,
            train_seqs,
            test_seqs,
            minutes,
            steps,
            cell_size,
            copies_cells,
            holdout_every,
            eval_every,
            seed,
            work,
            t0,
            (cell_dim, sampled_cells),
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


def _build_cells(
    scene: Path,
    store: Path,
    map_id: str,
    train_seqs: str,
    test_seqs: str,
    minutes: float | None,
    steps: int | None,
    cell_size: float,
    copies: int,
    holdout_every: int,
    eval_every: int,
    seed: int,
    work: Path,
    t0: float,
    layout: tuple[int, int] = (0, 0),
) -> None:
    from soar.cellmap.build import build_cell_map
    from soar.data.sequence import DatasetError

    opts = _cell_options(minutes, steps, cell_size, copies, holdout_every, eval_every, seed)
    _head_layout(opts, *layout)
    try:
        path, summary, timings = build_cell_map(
            scene, store, map_id, _split(train_seqs), _split(test_seqs), opts, work
        )
    except (ValueError, FileNotFoundError, DatasetError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    _report(path, summary, timings, time.perf_counter() - t0)


def _cell_options(
    minutes: float | None,
    steps: int | None,
    cell_size: float,
    copies: int,
    holdout_every: int,
    eval_every: int,
    seed: int,
) -> Any:
    """The cell route's options from the command line (one place for single and tiled maps)."""
    from soar.cellmap.build import CellBuildOptions
    from soar.cellmap.head import DEFAULT_STEPS, HeadTraining

    training = HeadTraining(steps=DEFAULT_STEPS if steps is None else steps, seed=seed)
    if minutes is not None:
        training.max_minutes = minutes
    return CellBuildOptions(
        cell_size=cell_size,
        copies=copies,
        training=training,
        holdout_every=holdout_every,
        eval_every=eval_every,
        seed=seed,
    )


def _head_layout(opts: Any, cell_dim: int, sampled_cells: int) -> None:
    if cell_dim < 0 or sampled_cells < 0:
        raise typer.BadParameter("--cell-dim and --sampled-cells must be >= 0")
    opts.head.cell_dim = cell_dim
    opts.training.sampled_cells = sampled_cells


@dataclass
class _Tiling:
    size: float
    overlap: float
    workers: int
    index: int | None
    staging: Path


def _build_tiled(
    scene: Path,
    store: Path,
    map_id: str,
    train_seqs: list[str],
    test_seqs: list[str],
    opts: Any,
    work: Path,
    tiling: _Tiling,
    t0: float,
) -> None:
    """A tiled map: every tile here (``workers`` at a time), or one tile (``--tile-index``) and,
    when it finds every tile staged, the assembly."""
    from soar.cellmap import tilebuild
    from soar.data.sequence import DatasetError

    timings: dict[str, float] = {}
    try:
        if tiling.size <= 0:
            raise ValueError("--tile-index needs --tile-size")
        tiles = tilebuild.plan_scene(scene, train_seqs, tiling.size, tiling.overlap)
        tiling.staging.mkdir(parents=True, exist_ok=True)
        if tiling.index is not None:
            if not 0 <= tiling.index < len(tiles):
                raise ValueError(
                    f"--tile-index {tiling.index}: the plan has {len(tiles)} tiles (0-{len(tiles) - 1})"
                )
            with Phase(timings, f"tile {tiles[tiling.index].name}"):
                tilebuild.build_tile(scene, tiles[tiling.index], map_id, train_seqs, opts, tiling.staging)
            packages = [tilebuild.staged_tile(tiling.staging, t, map_id) for t in tiles]
            missing = [t.name for t, p in zip(tiles, packages, strict=True) if p is None]
            if missing or not tilebuild.claim_assembly(tiling.staging):
                typer.echo(
                    f"staged tile {tiles[tiling.index].name}; waiting for {missing or 'the assembler'}",
                    err=True,
                )
                return
        else:
            typer.echo(f"{len(tiles)} tiles of {tiling.size:g} m, {tiling.workers} at a time", err=True)
            with Phase(timings, "tiles"):
                tilebuild.build_tiles(scene, tiles, map_id, train_seqs, opts, tiling.staging, tiling.workers)
            packages = [tilebuild.staged_tile(tiling.staging, t, map_id) for t in tiles]
        record = tilebuild.plan_record(tiles, tiling.size, tiling.overlap, tiling.workers)
        record.update({"scene": scene.name, "sequences": train_seqs})
        with Phase(timings, "assemble"):
            path, summary = tilebuild.assemble(
                store,
                map_id,
                tiles,
                [p for p in packages if p is not None],
                scene,
                test_seqs,
                opts,
                work,
                record,
                timings,
            )
    except (ValueError, FileNotFoundError, DatasetError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    _report(path, summary, timings, time.perf_counter() - t0)


def tiles_cmd(
    scene: Path = typer.Option(..., "--scene", help="Scene directory."),
    train_seqs: str = typer.Option("01,02", help="Training sequences."),
    tile_size: float = typer.Option(500.0, help="Tile width in metres."),
    tile_overlap: float = typer.Option(100.0, help="Training reaches this far past a tile."),
) -> None:
    """Print the tiles `soar map build --tile-size` would build (JSON): their count is an
    Indexed Job's completions."""
    import json

    from soar.cellmap.tilebuild import flight_positions
    from soar.data.sequence import DatasetError
    from soar.tiles import plan_tiles

    try:
        xy = flight_positions(scene, _split(train_seqs))
        tiles = plan_tiles(xy, tile_size, tile_overlap)
    except (ValueError, DatasetError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    frames = [int(t.contains(xy, t.margin).sum()) for t in tiles]
    out = [dict(t.to_dict(), index=i, frames=n) for i, (t, n) in enumerate(zip(tiles, frames, strict=True))]
    typer.echo(json.dumps({"tiles": len(tiles), "plan": out}, indent=2))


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
