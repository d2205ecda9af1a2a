"""`soar encoder train`: pretrain the shared, scene-agnostic encoder on generated scenes."""

from __future__ import annotations

import json
from pathlib import Path

import typer

encoder_app = typer.Typer(help="The shared encoder of fast map building.", no_args_is_help=True)


def train_cmd(
    out: Path = typer.Option(Path("runs/encoder"), help="Working directory (checkpoint, log, encoder.pt)."),
    minutes: float = typer.Option(None, help="Time budget (the run resumes where it stopped)."),
    steps: int = typer.Option(None, help="Step budget (with or instead of --minutes)."),
    scenes: int = typer.Option(8, help="Generated scenes in the pool (seeds from 1000)."),
    frames: int = typer.Option(120, help="Simulated frames per scene."),
    batch: int = typer.Option(1, help="Frame pairs (contrastive) or frames (regression) per step."),
    lr: float = typer.Option(1e-3),
    threads: int = typer.Option(1, help="Torch threads."),
    config: str = typer.Option("cpu", help="Network configuration of the encoder."),
    objective: str = typer.Option(
        "contrastive", help="contrastive (match places across scan pairs) or regression (per-scene heads)."
    ),
    warmup: int = typer.Option(50, help="Warm-up steps of the learning rate."),
    match_radius: float = typer.Option(
        2.0, help="contrastive: coarse points of two scans this close in the world are the same place (m)."
    ),
    fresh: bool = typer.Option(False, help="Start over instead of resuming."),
    install: bool = typer.Option(
        False, help="Copy the result into the package's assets as the shipped encoder."
    ),
) -> None:
    """Pretrain (or resume) the encoder; with --install it becomes the one `soar map build` uses."""
    import shutil

    from soar.fastmap.contrastive import PairOptions
    from soar.fastmap.encoder import ASSET_DIR, ENCODER_FILE
    from soar.fastmap.pretrain import PretrainOptions, pretrain

    try:
        opts = PretrainOptions(
            config=config, scenes=scenes, frames_per_scene=frames, steps=steps, minutes=minutes,
            lr=lr, batch=batch, threads=threads, objective=objective, warmup_steps=warmup,
            pairs=PairOptions(match_radius=match_radius, exclusion_radius=3.0 * match_radius),
        )  # fmt: skip
        info = pretrain(opts, out, resume=not fresh)
    except ValueError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps({k: v for k, v in info.items() if k != "options"}, indent=2))
    if install:
        ASSET_DIR.mkdir(parents=True, exist_ok=True)
        for name in (ENCODER_FILE, ENCODER_FILE + ".sha256"):
            shutil.copyfile(out / name, ASSET_DIR / name)
        typer.echo(f"installed {ASSET_DIR / ENCODER_FILE}")


def register(app: typer.Typer) -> None:
    encoder_app.command("train")(train_cmd)
    app.add_typer(encoder_app, name="encoder")
