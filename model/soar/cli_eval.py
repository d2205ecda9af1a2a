"""`soar eval`: a map package on test sequences, with the paper's metrics (the network's own
checkpoints and packages: `soar paper eval`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer


def _load_map(map_dir: Path):
    from soar.mappkg import MapError, open_map

    try:
        return open_map(map_dir)  # a version folder, or a map folder (its newest valid version)
    except MapError as exc:
        raise typer.BadParameter(str(exc)) from None


def _fmt(value: float | None) -> str:
    return "-" if value is None or value != value else f"{value:.3f}"  # value != value: NaN


def eval_command(
    data: Path = typer.Option(..., "--data", help="Scene folder holding the sequences (DATA/<scene>)."),
    out: Path = typer.Option(..., "--out", help="Output folder: summary.json, frames.json, plots."),
    map_dir: Path = typer.Option(
        ..., "--map", help="A map folder (its newest valid version) or one version folder."
    ),
    seqs: str = typer.Option("03,04", "--seqs", help="Comma-separated test sequences."),
    every: int = typer.Option(1, "--every", min=1, help="Evaluate every N-th frame."),
    topic: str = typer.Option(None, "--topic", help="Bags' PointCloud2 topic (where they have several)."),
    seed: int = typer.Option(0, "--seed", help="RANSAC seed."),
    gravity: str = typer.Option(
        "imu",
        "--gravity",
        help="Cell maps: level with the data set's IMU gravity (imu), the scan's own estimate "
        "(scan), or not at all, solving 6-DoF (none).",
    ),
) -> None:
    """Evaluate a map: Recall@1, SR, RTE/RRE, errors, confidence calibration."""
    from rich.console import Console

    from soar.data.recording import BAG_TOPIC
    from soar.evaluate import run_evaluation

    BAG_TOPIC.set(topic)  # this command's bags, opened in this context
    sequences = _test_sequences(data, seqs, gravity)
    model = _load_map(map_dir)
    # The map's confidence model for the route evaluated: the 6-DoF one without gravity.
    confidence = model.config.confidence6 if gravity == "none" else model.config.confidence4
    console = Console()
    try:
        summary = run_evaluation(
            model,
            sequences,
            out,
            every=every,
            confidence=confidence,
            seed=seed,
            meta={"map": str(map_dir), "data": str(data)},
            gravity=gravity,
        )
    except (OSError, ValueError) as exc:  # unreadable or malformed scan files mid-run
        console.print(f"[red]evaluation stopped: {exc}[/red]")
        raise typer.Exit(1) from None
    _print_results(console, summary, out)


def _test_sequences(data: Path, seqs: str, gravity: str) -> list[Any]:
    """The test sequences ``--seqs`` of ``data``, opened, once ``--gravity`` is known to be valid:
    usage errors come before the map is loaded."""
    from soar.data.sequence import DatasetError, open_sequence
    from soar.evaluate import GRAVITY

    if gravity not in GRAVITY:
        raise typer.BadParameter(f"--gravity must be one of {GRAVITY}, got {gravity!r}")
    names = [s.strip() for s in seqs.split(",") if s.strip()]
    if not names:
        raise typer.BadParameter("--seqs names no sequence")
    try:
        return [open_sequence(data / name) for name in names]
    except DatasetError as exc:
        raise typer.BadParameter(str(exc)) from None


def _print_results(console: Any, summary: dict[str, Any], out: Path) -> None:
    """The metrics table, the confidence calibration and where the files went."""
    from soar.evaluate import results_table

    console.print(results_table(summary["sequences"], title="SOAR evaluation"))
    cal = summary["calibration"]
    console.print(
        f"confidence ({cal['protocol']}, {cal['frames']} frames): ECE {_fmt(cal['ece'])}, "
        f"Brier {_fmt(cal['brier'])}, AUROC {_fmt(cal['auroc'])}"
    )
    console.print(f"wrote {out / 'summary.json'}, {out / 'frames.json'} and plots")


def register(app: typer.Typer) -> None:
    """Add `soar eval` to the root app."""
    app.command("eval")(eval_command)
