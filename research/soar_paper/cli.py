"""`soar paper ...`: the paper network's commands (train, build, export, eval).

Each needs the `paper` extra (torch, onnx), imported only when the command runs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

paper_app = typer.Typer(
    help="The paper's full network: a research route for GPU machines (never served).", no_args_is_help=True
)


@paper_app.callback()
def _needs_the_extra() -> None:
    """Every `soar paper` command trains or runs the network: without torch, say which extra."""
    import importlib.util

    missing = [m for m in ("torch", "onnx") if importlib.util.find_spec(m) is None]
    if missing:
        typer.secho(
            f"error: the paper network needs {', '.join(missing)}: pip install 'soar[paper]'",
            fg=typer.colors.RED,
            err=True,
        )
        raise typer.Exit(2)


def register(app: typer.Typer) -> None:
    """Add `soar paper` and its commands to the root app."""
    from soar_paper.build import build_network, export_cmd

    paper_app.command("build")(build_network)
    paper_app.command("export")(export_cmd)
    paper_app.command("eval")(eval_command)
    app.add_typer(paper_app, name="paper")

    @paper_app.command()
    def train(
        data: Path = typer.Option(..., help="Scene folder, e.g. data/synth/town"),
        train_seqs: str = typer.Option("01,02", help="Comma-separated training sequences"),
        config: str = typer.Option("cpu", help="Named network configuration: cpu | cpu-ctx | paper"),
        out: Path = typer.Option(..., help="Run folder (checkpoint last.pt, log.jsonl)"),
        minutes: float | None = typer.Option(None, help="Time budget"),
        steps: int | None = typer.Option(None, help="Optimizer steps"),
        resume: bool = typer.Option(False, help="Continue from OUT/last.pt"),
        form: str = typer.Option("soar", help="Layer form: soar | literal"),
        xyz_input: bool = typer.Option(False, help="Ablation: raw xyz instead of the constant input"),
        first_softmax: bool = typer.Option(False, help="Ablation: softmax in the first LoSWAtt"),
        no_pos: bool = typer.Option(False, help="Ablation: no positional encoding"),
        lr: float = typer.Option(2e-3, help="Adam learning rate (cosine schedule)"),
        batch: int = typer.Option(1, help="Frames per optimizer step"),
        augment: float = typer.Option(0.5, help="Probability of yaw/dropout/jitter augmentation per frame"),
        stride: int = typer.Option(1, help="Use every n-th frame"),
        seed: int = typer.Option(0),
        threads: int = typer.Option(2, help="torch CPU threads"),
        cache: Path | None = typer.Option(None, help="Preprocessing cache (default OUT/cache)"),
    ) -> None:
        """Train on DATA/<seq> for each training sequence (DistributedDataParallel under torchrun)."""
        from soar_paper.nn.config import named_config
        from soar_paper.train import SequenceFrames, TrainOptions
        from soar_paper.train import train as run_training

        seqs = [s.strip() for s in train_seqs.split(",") if s.strip()]
        paths = [data / s for s in seqs]
        missing = [str(p) for p in paths if not p.is_dir()]
        if missing:
            raise typer.BadParameter(f"no sequence folders {missing}", param_hint="--data/--train-seqs")
        try:
            model_cfg, geom_cfg = named_config(
                config, form=form, xyz_input=xyz_input, first_softmax=first_softmax, no_pos=no_pos
            )
            opts = TrainOptions(
                steps=steps, minutes=minutes, lr=lr, batch=batch, augment=augment, seed=seed,
                threads=threads, cache_dir=str(cache or out / "cache"),
            )  # fmt: skip
            source = SequenceFrames(paths, stride=stride)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
        typer.echo(f"training {config}/{form} on {len(source)} frames of {data} ({', '.join(seqs)})")
        summary = run_training(source, model_cfg, geom_cfg, opts, out, resume=resume)
        summary["data"], summary["sequences"] = str(data), seqs
        (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
        typer.echo(json.dumps(summary, indent=2))


def eval_command(
    data: Path = typer.Option(..., "--data", help="Scene folder holding the sequences (DATA/<scene>)."),
    out: Path = typer.Option(..., "--out", help="Output folder: summary.json, frames.json, plots."),
    checkpoint: Path | None = typer.Option(None, "--checkpoint", help="A training checkpoint."),
    map_dir: Path | None = typer.Option(None, "--map", help="A network map package (or its map folder)."),
    seqs: str = typer.Option("03,04", "--seqs", help="Comma-separated test sequences."),
    every: int = typer.Option(1, "--every", min=1, help="Evaluate every N-th frame."),
    solver: str = typer.Option("own", "--solver", help="Pose solver: own | open3d (the reference)."),
    seed: int = typer.Option(0, "--seed", help="RANSAC seed."),
    threads: int = typer.Option(2, "--threads", min=1, help="torch threads for the checkpoint predictor."),
) -> None:
    """Evaluate a network checkpoint or network map: Recall@1, SR, RTE/RRE, confidence calibration."""
    from rich.console import Console

    from soar.evaluate import results_table, run_evaluation
    from soar_paper.evaluate import SOLVERS, correspondence_frame

    if solver not in SOLVERS:
        raise typer.BadParameter(f"--solver must be one of {SOLVERS}, got {solver!r}")
    if (checkpoint is None) == (map_dir is None):
        raise typer.BadParameter("give exactly one of --checkpoint or --map")
    sequences = _test_sequences(data, seqs)
    if checkpoint is not None:
        predictor, meta, confidence, params = _checkpoint_predictor(checkpoint, threads)
    else:
        assert map_dir is not None  # exactly one of the two is given (checked above)
        predictor, meta, confidence, params = _map_predictor(map_dir)
    summary = run_evaluation(
        predictor,
        sequences,
        out,
        frame_fn=correspondence_frame(solver, params),
        every=every,
        confidence=confidence,
        seed=seed,
        meta={**meta, "data": str(data), "solver": solver},
    )
    Console().print(results_table(summary["sequences"], title=f"paper network ({solver} solver)"))


def _test_sequences(data: Path, seqs: str) -> list[Any]:
    """The test sequences ``--seqs`` of ``data``, opened (a usage error where one is missing)."""
    from soar.data.sequence import DatasetError, open_sequence

    names = [s.strip() for s in seqs.split(",") if s.strip()]
    try:
        return [open_sequence(data / name) for name in names]
    except DatasetError as exc:
        raise typer.BadParameter(str(exc)) from None


def _checkpoint_predictor(checkpoint: Path, threads: int) -> tuple[Any, dict[str, str], Any, Any]:
    """(predictor, meta, confidence, RANSAC parameters) of a training checkpoint run in torch: no
    fitted confidence (the evaluation fits one) and the default RANSAC parameters."""
    from soar.pose import RansacParams

    if not checkpoint.is_file():
        raise typer.BadParameter(f"{checkpoint}: no such checkpoint file")
    import torch

    from soar_paper.nn.predict import TorchPredictor

    torch.set_num_threads(threads)
    return TorchPredictor(checkpoint), {"checkpoint": str(checkpoint)}, None, RansacParams()


def _map_predictor(map_dir: Path) -> tuple[Any, dict[str, str], Any, Any]:
    """(predictor, meta, confidence, RANSAC parameters) of a network map package: the confidence
    and the RANSAC parameters its manifest records."""
    from soar.package import MapError
    from soar.pose import Confidence, RansacParams
    from soar_paper.maps import open_network_map

    try:
        net_map = open_network_map(map_dir)
    except MapError as exc:
        raise typer.BadParameter(str(exc)) from None
    confidence = Confidence.from_dict(net_map.manifest["confidence"])
    params = RansacParams.from_dict(net_map.manifest["ransac"])
    return net_map, {"map": str(map_dir)}, confidence, params
