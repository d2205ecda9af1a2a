"""`soar map build`: from training flights to an evaluated, servable cell map.

Runs ``soar.cellmap.build`` (descriptors -> head -> surface layer -> export -> calibrate ->
evaluate -> package), each phase with its progress line and elapsed time. The paper network's
build is ``soar paper build`` (``soar.paper.build``).
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from soar.buildreport import report
from soar.buildsteps import split_list

map_app = typer.Typer(help="Build maps from training flights.", no_args_is_help=True)


def build_cmd(
    scene: Path = typer.Option(..., "--scene", help="Scene directory (e.g. data/synth/town)."),
    out: Path = typer.Option(..., "--out", help="Where the map goes: STORE/MAP_ID."),
    train_seqs: str = typer.Option("01,02", help="Training sequences."),
    test_seqs: str = typer.Option("03,04", help="Test sequences for the metrics in the manifest."),
    minutes: float = typer.Option(None, help="Head training time budget (default 4 min)."),
    holdout_every: int = typer.Option(10, help="Hold out every k-th training frame for the confidence."),
    eval_every: int = typer.Option(1, help="Evaluate every n-th test frame."),
    work: Path = typer.Option(None, help="Reports (default runs/MAP_ID)."),
    seed: int = typer.Option(0),
    cell_size: float = typer.Option(12.0, help="World cell size in metres."),
    copies: int = typer.Option(2, "--augment-copies", help="Descriptor passes (clean + augmented)."),
) -> None:
    """Build a cell map from a scene's flights: train, export, calibrate and evaluate, in one command."""
    from soar.package import validate_map_id

    store, map_id = out.parent, validate_map_id(out.name)
    _build_cells(
        scene,
        store,
        map_id,
        train_seqs,
        test_seqs,
        minutes,
        cell_size,
        copies,
        holdout_every,
        eval_every,
        seed,
        work or Path("runs") / map_id,
        time.perf_counter(),
    )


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
    from soar.mappkg import load_map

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
            scene, store, map_id, split_list(train_seqs), split_list(test_seqs), opts, work, load=load_map
        )
    except (ValueError, FileNotFoundError, DatasetError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    report(path, summary, timings, time.perf_counter() - t0)


def register(app: typer.Typer) -> None:
    """Add `soar map build` to the root app."""
    map_app.command("build")(build_cmd)
    app.add_typer(map_app, name="map")
