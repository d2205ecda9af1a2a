"""`soar data synth` and `soar data stats`."""

from __future__ import annotations

from pathlib import Path

import typer

data_app = typer.Typer(help="Synthetic UAV LiDAR benchmark and data-set statistics.", no_args_is_help=True)


@data_app.command("synth")
def synth(
    out: Path = typer.Option(Path("data/synth"), "--out", help="Output folder (one sub-folder per scene)."),
    scenes: str = typer.Option("lab,campus,town,road", help="Comma-separated scene kinds."),
    seed: int = typer.Option(0, help="Seed: the same seed gives identical bytes."),
    preset: str = typer.Option("os1-32-512", help="Sensor preset: os1-128 or os1-32-512."),
    extent: float = typer.Option(320.0, help="Scene extent in metres (square)."),
    frames: int = typer.Option(
        None,
        "--frames",
        help="Stored frames per sequence (default: 200 at 320 m, more over larger scenes so the "
        "flights cover them; soar.data.flights.coverage).",
    ),
    rate: float = typer.Option(1.0, "--rate", help="Stored frames per second of flight."),
) -> None:
    """Generate scenes, UAV flights (01, 02 train; 03, 04 test) and simulated scans."""
    import time

    from tqdm import tqdm

    from soar.data.sensor import PRESETS
    from soar.data.synth import TEST, TRAIN, SynthConfig, synth_scene

    if preset not in PRESETS:
        raise typer.BadParameter(
            f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}", param_hint="--preset"
        )
    if frames is None:
        from soar.data.flights import coverage

        frames = coverage(extent).frames
    try:
        cfg = SynthConfig(
            tuple(s.strip() for s in scenes.split(",") if s.strip()), seed, preset, extent, frames, rate
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    t0 = time.perf_counter()
    seqs = TRAIN + TEST
    for kind in cfg.scenes:
        with tqdm(total=len(seqs) * cfg.frames, desc=f"{kind:>6}", unit="frame") as bar:
            try:
                summary = synth_scene(kind, out, cfg, on_frame=bar.update)
            except ValueError as exc:
                raise typer.BadParameter(str(exc)) from exc
        pts = summary["points"]
        typer.echo(
            f"{kind}: {summary['triangles']} triangles, "
            + ", ".join(f"{s} {pts[s] / cfg.frames:.0f} pts/frame" for s in seqs)
        )
    typer.echo(
        f"wrote {len(cfg.scenes)} scenes x {len(seqs)} sequences to {out} in {time.perf_counter() - t0:.1f} s"
    )


@data_app.command("stats")
def stats(
    data: Path = typer.Argument(
        ..., help="Benchmark folder (as written by `soar data synth`) or one scene folder."
    ),
    scene: str = typer.Option("", "--scene", help="Comma-separated scenes (default: all)."),
    out: Path = typer.Option(None, "--out", help="Where stats.json and the plots go (default DATA/stats)."),
    revisit_radius: float = typer.Option(10.0, help="Revisit: a training frame within this distance (m)."),
) -> None:
    """Overlap, position/yaw offset, revisit rate and curvature of test vs training sequences."""
    from soar.data.statistics import run_stats

    try:
        run_stats(data, [s for s in scene.split(",") if s], out, revisit_radius)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc


def register(app: typer.Typer) -> None:
    """Add `soar data ...` to the root app."""
    app.add_typer(data_app, name="data")
