"""`soar map build` and `soar map tiles`: from training flights to an evaluated, servable cell map.

Runs ``soar.cellmap.build`` (descriptors -> head -> surface layer -> export -> calibrate ->
evaluate -> package), each phase with its progress line and elapsed time; with
``--tile-size``, a tiled map (``soar.cellmap.tilebuild``). The paper network's build is
``soar paper build`` (``soar_paper.build``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import typer

from soar.buildreport import report
from soar.buildsteps import Phase, split_list

map_app = typer.Typer(help="Build maps from training flights.", no_args_is_help=True)


def build_cmd(
    scene: Path = typer.Option(None, "--scene", help="Scene directory (e.g. data/synth/town)."),
    out: Path = typer.Option(..., "--out", help="Where the map goes: STORE/MAP_ID."),
    survey: Path = typer.Option(
        None,
        "--survey",
        help="Instead of --scene: a survey tile (LAS/LAZ/E57/PLY/PCD); flights are simulated over it.",
    ),
    survey_units: str = typer.Option("auto", "--survey-units", help="With --survey: auto, m, ft or us-ft."),
    bounds: str = typer.Option(
        None, "--bounds", help="With --survey: XMIN,YMIN,XMAX,YMAX, the part read (the file's own units)."
    ),
    recording: Path = typer.Option(None, help="Instead of --scene: a log (pcap/OSF, bag, scan folder)."),
    trajectory: Path = typer.Option(None, help="With --recording: its poses from a TUM or KITTI file."),
    map_share: float = typer.Option(0.7, help="With --recording: the share of frames mapped (the first)."),
    test_every: int = typer.Option(
        0, help="With --recording: every k-th frame a query, the rest the map (a pass that never returns)."
    ),
    refine: bool = typer.Option(True, help="With --recording: refine the map's poses by scan-to-map ICP."),
    topic: str = typer.Option(None, help="With --recording: a bag's cloud topic (where it has several)."),
    pose_topic: str = typer.Option(None, help="With --recording: a bag's odometry/pose topic (of several)."),
    train_seqs: str = typer.Option("01,02", help="Training sequences."),
    test_seqs: str = typer.Option("03,04", help="Test sequences for the metrics in the manifest."),
    minutes: float = typer.Option(
        None,
        help="A safety cap on the head's training time (default 60 min; a build it cuts short says so).",
    ),
    steps: int = typer.Option(
        None,
        help="Head training steps (default: 11.1 passes over the rows, 1000-6000; the same on any machine).",
    ),
    holdout_every: int = typer.Option(10, help="Hold out every k-th training frame for the confidence."),
    eval_every: int = typer.Option(1, help="Evaluate every n-th test frame."),
    work: Path = typer.Option(None, help="Reports (default runs/MAP_ID)."),
    seed: int = typer.Option(0),
    cell_size: float = typer.Option(12.0, help="World cell size in metres."),
    copies: int = typer.Option(2, "--augment-copies", help="Descriptor passes (clean + augmented)."),
    cell_dim: int = typer.Option(
        None,
        help="Numbers per cell code (0: a classifier row and an embedding of the width per cell). "
        "Default: rows up to 2,500 cells, 128-number codes above (docs/scale.md).",
    ),
    sampled_cells: int = typer.Option(
        None,
        help="Cells scored per training step besides the batch's own (0: every cell). "
        "Default: every cell up to 2,500 cells, 2,048 drawn above.",
    ),
    tile_size: float = typer.Option(
        0.0, help="Build a tiled map of tiles this many metres wide (0: one map)."
    ),
    tile_overlap: float = typer.Option(100.0, help="Tiled: training reaches this far past a tile."),
    workers: int = typer.Option(
        1,
        help="Tiled: tiles built at once (local processes; they share the head's training threads).",
    ),
    tile_index: int = typer.Option(
        None,
        help="Tiled: build only this tile into --staging (one pod of an Indexed Job); the caller that "
        "finds every tile staged assembles the map.",
    ),
    staging: Path = typer.Option(None, help="Tiled: where tiles are staged (default WORK/tiles)."),
) -> None:
    """Build a cell map from a scene's flights: train, export, calibrate and evaluate, in one command."""
    from soar.package import validate_map_id

    store, map_id = out.parent, validate_map_id(out.name)
    work = work or Path("runs") / map_id
    if sum(p is not None for p in (scene, survey, recording)) != 1:
        raise typer.BadParameter("give exactly one of --scene, --survey and --recording")
    if survey is not None:
        scene = survey_flights(survey, survey_units, work, seed, bounds)
    if recording is not None:
        scene = recording_scene(
            recording, trajectory, (map_share, test_every), refine, work, (topic, pose_topic)
        )
        train_seqs, test_seqs = "01", "02"
    t0 = time.perf_counter()
    from soar.cellmap.build import CellBuildOptions  # torch: once the inputs are known
    from soar.cellmap.head import HeadTraining

    training = HeadTraining(steps=steps or 0, seed=seed)
    if minutes is not None:
        training.max_minutes = minutes
    opts = CellBuildOptions(
        cell_size=cell_size,
        copies=copies,
        training=training,
        holdout_every=holdout_every,
        eval_every=eval_every,
        seed=seed,
    )
    _head_layout(opts, cell_dim, sampled_cells)
    job = _Build(scene, store, map_id, split_list(train_seqs), split_list(test_seqs), opts, work)
    tiling = None
    if tile_size > 0 or tile_index is not None:
        tiling = _Tiling(tile_size, tile_overlap, workers, tile_index, staging or work / "tiles")
    _build(job, tiling, t0)


def survey_flights(survey: Path, units: str, work: Path, seed: int, bounds: str | None = None) -> Path:
    """`--survey`: the benchmark's flights simulated over a survey tile, under WORK/survey."""
    from soar.data.survey import synth_survey
    from soar.data.synth import SynthConfig

    try:
        cfg = SynthConfig(scenes=(), seed=seed)
        summary = synth_survey(survey, work / "survey", cfg, units=units, bounds=bounds)
    except (ValueError, OSError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--survey") from None
    typer.echo(
        f"survey {survey.name}: {summary['triangles']} triangles, flights in {summary['path']}", err=True
    )
    return Path(summary["path"])


def recording_scene(
    log: Path,
    trajectory: Path | None,
    split: tuple[float, int],
    refine: bool,
    work: Path,
    topics: tuple[str | None, str | None] = (None, None),
) -> Path:
    """`--recording`: the log split (in time, or every k-th frame) into WORK/recording/01 (the map)
    and 02 (the test); ``topics``: a bag's cloud and pose topics."""
    from soar.data.fromlog import prepare_recording
    from soar.data.recording import BAG_POSE_TOPIC, BAG_TOPIC

    tokens = BAG_TOPIC.set(topics[0]), BAG_POSE_TOPIC.set(topics[1])
    try:
        s = prepare_recording(log, work / "recording", trajectory, split[0], refine, split[1])
    except (ValueError, OSError) as exc:  # DatasetError is a ValueError
        raise typer.BadParameter(str(exc), param_hint="--recording") from None
    finally:
        BAG_TOPIC.reset(tokens[0])
        BAG_POSE_TOPIC.reset(tokens[1])
    n, skipped, r = s["frames"], s["skipped_without_pose"], s.get("refine")
    typer.echo(f"{log.name}: {n['01']} map + {n['02']} test frames, {skipped} without a pose", err=True)
    if (lv := s["level"]).get("levelled"):
        typer.echo(f"levelled the world by {lv['tilt_deg']:.2f} deg ({lv['source']} gravity)", err=True)
    if r:
        t, a = r["shift_m"], r["turn_deg"]
        change = f"median {100 * t['median']:.1f} cm {a['median']:.2f} deg, max {100 * t['max']:.1f} cm"
        change += f" {a['max']:.2f} deg ({work / 'recording' / 'refine.json'})"
        typer.echo(f"refined {r['refined']}/{r['frames']} map poses: {change}", err=True)
    return work / "recording"


@dataclass
class _Build:
    """What one `soar map build` builds from, where to and how."""

    scene: Path
    store: Path
    map_id: str
    train_seqs: list[str]
    test_seqs: list[str]
    opts: Any
    work: Path


def _build(job: _Build, tiling: _Tiling | None, t0: float) -> None:
    """One map (``tiling`` None) or a tiled one (``_build_tiled``), reported; a bad input is an
    error line and exit code 2."""
    from soar.cellmap.build import build_cell_map
    from soar.data.sequence import DatasetError
    from soar.mappkg import load_map

    timings: dict[str, float] = {}
    try:
        if tiling is None:
            path, summary, timings = build_cell_map(
                job.scene,
                job.store,
                job.map_id,
                job.train_seqs,
                job.test_seqs,
                job.opts,
                job.work,
                load=load_map,
            )
        else:
            built = _build_tiled(job, tiling, timings)
            if built is None:
                return  # another tile is still building, or another caller assembles
            path, summary = built
    except (ValueError, FileNotFoundError, DatasetError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    report(path, summary, timings, time.perf_counter() - t0)


def _head_layout(opts: Any, cell_dim: int | None, sampled_cells: int | None) -> None:
    """The head's per-cell layout (docs/scale.md). Neither option given: chosen by the map's
    cell count when the cells are known (``soar.cellmap.build.large_head``); either given: that
    layout whatever the size (the other option 0)."""
    if cell_dim is None and sampled_cells is None:
        return
    if (cell_dim or 0) < 0 or (sampled_cells or 0) < 0:
        raise typer.BadParameter("--cell-dim and --sampled-cells must be >= 0")
    opts.head.cell_dim = cell_dim or 0
    opts.training.sampled_cells = sampled_cells or 0
    opts.large_map_cells = 0


@dataclass
class _Tiling:
    size: float
    overlap: float
    workers: int
    index: int | None
    staging: Path


def _build_tiled(
    job: _Build, tiling: _Tiling, timings: dict[str, float]
) -> tuple[Path, dict[str, Any]] | None:
    """A tiled map: every tile here (``workers`` at a time), or one tile (``--tile-index``) and,
    when it finds every tile staged, the assembly (None when this caller does not assemble)."""
    from soar.cellmap import tilebuild
    from soar.mappkg import load_map
    from soar.tiles import plan_tiles

    if tiling.size <= 0:
        raise ValueError("--tile-index needs --tile-size")
    tiles = plan_tiles(tilebuild.flight_positions(job.scene, job.train_seqs), tiling.size, tiling.overlap)
    tiling.staging.mkdir(parents=True, exist_ok=True)
    if tiling.index is not None:
        packages = _stage_one_tile(job, tiles, tiling.index, tiling, timings)
        if packages is None:
            return None
    else:
        typer.echo(f"{len(tiles)} tiles of {tiling.size:g} m, {tiling.workers} at a time", err=True)
        with Phase(timings, "tiles"):
            tilebuild.build_tiles(
                job.scene,
                tiles,
                job.map_id,
                job.train_seqs,
                job.opts,
                tiling.staging,
                load_map,
                tiling.workers,
            )
        packages = [tilebuild.staged_tile(tiling.staging, t, job.map_id) for t in tiles]
    # The staged tiles as one tiled map in the store, evaluated on the test sequences.
    record = tilebuild.plan_record(tiles, tiling.size, tiling.overlap, tiling.workers)
    record.update({"scene": job.scene.name, "sequences": job.train_seqs})
    with Phase(timings, "assemble"):
        return tilebuild.assemble(
            job.store,
            job.map_id,
            tiles,
            [p for p in packages if p is not None],
            job.scene,
            job.test_seqs,
            job.opts,
            job.work,
            record,
            timings,
            load_map,
        )


def _stage_one_tile(
    job: _Build, tiles: list[Any], index: int, tiling: _Tiling, timings: dict[str, float]
) -> list[Path | None] | None:
    """`--tile-index`: build tile ``index`` into the staging directory (one pod of an Indexed Job).
    Returns every tile's staged package when this caller is the one to assemble them, else None
    (after saying what it waits for)."""
    from soar.cellmap import tilebuild
    from soar.mappkg import load_map

    if not 0 <= index < len(tiles):
        raise ValueError(f"--tile-index {index}: the plan has {len(tiles)} tiles (0-{len(tiles) - 1})")
    tile = tiles[index]
    with Phase(timings, f"tile {tile.name}"):
        tilebuild.build_tile(job.scene, tile, job.map_id, job.train_seqs, job.opts, tiling.staging, load_map)
    packages = [tilebuild.staged_tile(tiling.staging, t, job.map_id) for t in tiles]
    missing = [t.name for t, p in zip(tiles, packages, strict=True) if p is None]
    # Claimed only once every tile is staged: of the pods that find them all, exactly one assembles.
    if missing or not tilebuild.claim_assembly(tiling.staging):
        typer.echo(f"staged tile {tile.name}; waiting for {missing or 'the assembler'}", err=True)
        return None
    return packages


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
        xy = flight_positions(scene, split_list(train_seqs))
        tiles = plan_tiles(xy, tile_size, tile_overlap)
    except (ValueError, DatasetError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    frames = [int(t.contains(xy, t.margin).sum()) for t in tiles]
    out = [dict(t.to_dict(), index=i, frames=n) for i, (t, n) in enumerate(zip(tiles, frames, strict=True))]
    typer.echo(json.dumps({"tiles": len(tiles), "plan": out}, indent=2))


def register(app: typer.Typer) -> None:
    """Add `soar map build` and `soar map tiles` to the root app."""
    map_app.command("build")(build_cmd)
    map_app.command("tiles")(tiles_cmd)
    app.add_typer(map_app, name="map")
