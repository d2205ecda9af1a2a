"""`soar train`: fit a SOAR model to the training sequences of one scene."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add this area's commands to the root app."""

    @app.command()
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
        from soar.nn.config import named_config
        from soar.train import SequenceFrames, TrainOptions
        from soar.train import train as run_training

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
