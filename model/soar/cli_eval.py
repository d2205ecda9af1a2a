"""`soar eval`: a checkpoint or a map package on test sequences, with the paper's metrics."""

from __future__ import annotations

from pathlib import Path

import typer


def _load_predictor(checkpoint: Path | None, map_dir: Path | None):
    """-> (predictor, confidence or None, ransac params or None, description)."""
    if (checkpoint is None) == (map_dir is None):
        raise typer.BadParameter("give exactly one of --checkpoint or --map")
    if checkpoint is not None:
        if not checkpoint.is_file():
            raise typer.BadParameter(f"{checkpoint}: no such checkpoint file")
        try:
            from soar.nn.predict import TorchPredictor
        except ImportError as exc:
            raise typer.BadParameter(f"the torch predictor is unavailable ({exc})") from None
        return TorchPredictor(checkpoint), None, None, {"checkpoint": str(checkpoint)}
    try:
        from soar.mappkg import MapError, open_map
    except ImportError as exc:
        raise typer.BadParameter(f"map packages are not supported by this installation ({exc})") from None
    try:
        model = open_map(map_dir)  # a version folder, or a map folder (its newest valid version)
    except MapError as exc:
        raise typer.BadParameter(str(exc)) from None
    return model, getattr(model, "confidence", None), getattr(model, "ransac", None), {"map": str(map_dir)}


def _fmt(value: float | None) -> str:
    return "-" if value is None or value != value else f"{value:.3f}"  # value != value: NaN


def register(app: typer.Typer) -> None:
    """Add `soar eval` to the root app."""

    @app.command("eval")
    def eval_command(
        data: Path = typer.Option(..., "--data", help="Scene folder holding the sequences (DATA/<scene>)."),
        out: Path = typer.Option(..., "--out", help="Output folder: summary.json, frames.json, plots."),
        checkpoint: Path | None = typer.Option(None, "--checkpoint", help="A training checkpoint."),
        map_dir: Path | None = typer.Option(
            None, "--map", help="A map folder (its newest valid version) or one version folder."
        ),
        seqs: str = typer.Option("03,04", "--seqs", help="Comma-separated test sequences."),
        every: int = typer.Option(1, "--every", min=1, help="Evaluate every N-th frame."),
        solver: str = typer.Option("own", "--solver", help="Pose solver: own | open3d (the reference)."),
        seed: int = typer.Option(0, "--seed", help="RANSAC seed."),
        threads: int = typer.Option(
            2, "--threads", min=1, help="torch threads for the checkpoint predictor."
        ),
        gravity: str = typer.Option(
            "imu",
            "--gravity",
            help="Cell maps: level with the data set's IMU gravity (imu), the scan's own estimate "
            "(scan), or not at all, solving 6-DoF (none).",
        ),
    ) -> None:
        """Evaluate a checkpoint or a map: Recall@1, SR, RTE/RRE, errors, confidence calibration."""
        from rich.console import Console

        from soar.evaluate import GRAVITY, SOLVERS, results_table, run_evaluation
        from soar.pose import Confidence, RansacParams

        if solver not in SOLVERS:
            raise typer.BadParameter(f"--solver must be one of {SOLVERS}, got {solver!r}")
        if gravity not in GRAVITY:
            raise typer.BadParameter(f"--gravity must be one of {GRAVITY}, got {gravity!r}")
        names = [s.strip() for s in seqs.split(",") if s.strip()]
        if not names:
            raise typer.BadParameter("--seqs names no sequence")
        from soar.data.sequence import DatasetError, open_sequence

        try:
            sequences = [open_sequence(data / name) for name in names]
        except DatasetError as exc:
            raise typer.BadParameter(str(exc)) from None
        if checkpoint is not None:
            import torch

            torch.set_num_threads(threads)
        predictor, confidence, ransac, meta = _load_predictor(checkpoint, map_dir)
        params = ransac if isinstance(ransac, RansacParams) else RansacParams()
        if gravity == "none" and getattr(predictor, "pipeline", None) is not None:
            confidence = Confidence.from_dict(predictor.manifest.get("confidence_6dof"))
        console = Console()
        try:
            summary = run_evaluation(
                predictor,
                sequences,
                out,
                params,
                solver=solver,
                every=every,
                confidence=confidence,
                seed=seed,
                meta={**meta, "data": str(data)},
                gravity=gravity,
            )
        except (OSError, ValueError) as exc:  # unreadable or malformed scan files mid-run
            console.print(f"[red]evaluation stopped: {exc}[/red]")
            raise typer.Exit(1) from None
        console.print(results_table(summary["sequences"], title=f"SOAR evaluation ({solver} solver)"))
        cal = summary["calibration"]
        console.print(
            f"confidence ({cal['protocol']}, {cal['frames']} frames): ECE {_fmt(cal['ece'])}, "
            f"Brier {_fmt(cal['brier'])}, AUROC {_fmt(cal['auroc'])}"
        )
        console.print(f"wrote {out / 'summary.json'}, {out / 'frames.json'} and plots")
