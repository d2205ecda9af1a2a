"""Encoder pretraining on generated scenes, by one of two objectives.

contrastive (the default, ``soar.fastmap.contrastive``): each step draws a scene of the pool
and a pair of its frames whose sensors lie close, augments both, and asks the features of
the same world place to match across the two scans (InfoNCE).
regression (ACE's protocol): each step draws one frame and regresses the coarse points'
scene coordinates with that scene's own head; only the encoder is kept. The scene
coordinates of different scenes are unrelated, so the shared part can only learn what is
common. In a CPU budget it did not move the encoder (docs/mapping.md).
Resumable: ``last.pt`` holds encoder, heads, optimizer and step; frames are regenerated
deterministically from the seeds, so nothing but the checkpoint is stored.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from soar.fastmap.contrastive import PairOptions, info_nce, pair_table
from soar.fastmap.encoder import Encoder, encoder_state, make_head, save_encoder
from soar.fastmap.synthframes import PRETRAIN_SEED, stream_scene
from soar.nn.checkpoint import save_atomic
from soar.train import augment, budget_spent, lr_at, world_targets

OBJECTIVES = ("contrastive", "regression")


@dataclass
class PretrainOptions:
    config: str = "cpu"
    objective: str = "contrastive"
    scenes: int = 8
    frames_per_scene: int = 120
    steps: int | None = None
    minutes: float | None = None
    lr: float = 1e-3
    warmup_steps: int = 50
    batch: int = 2  # frames (regression) or frame pairs (contrastive) per optimizer step
    dropout: float = 0.1
    jitter: float = 0.01
    threads: int = 1
    ckpt_every: int = 25
    seed: int = 0
    pairs: PairOptions = field(default_factory=PairOptions)

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.steps is None and self.minutes is None:
            raise ValueError("give a step count, a time budget in minutes, or both")
        if self.scenes < 1 or self.frames_per_scene < 1 or self.batch < 1:
            raise ValueError("scenes, frames_per_scene and batch must be >= 1")


def pretrain(
    opts: PretrainOptions, out_dir: str | Path, resume: bool = True, progress: bool = True
) -> dict[str, Any]:
    """Train (or continue) the shared encoder; writes ``last.pt``, ``log.jsonl`` and ``encoder.pt``."""
    from tqdm import tqdm

    from soar.geometry import preprocess
    from soar.nn.config import named_config
    from soar.nn.model import SoarNet
    from soar.nn.predict import to_tensors

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(opts.threads)
    model_cfg, geom_cfg = named_config(opts.config)
    torch.manual_seed(opts.seed)
    net = SoarNet(model_cfg, geom_cfg)
    heads = nn.ModuleList(
        make_head(model_cfg.dims[-1], model_cfg.head_width, model_cfg.head_layers) for _ in range(opts.scenes)
    )
    params = [p for k, p in net.named_parameters() if not k.startswith("head.")] + list(heads.parameters())
    optim = torch.optim.Adam(params, lr=opts.lr)
    ckpt_path = out / "last.pt"
    step, elapsed0 = 0, 0.0
    if resume and ckpt_path.exists():
        blob = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        old = blob["options"]
        if (old["config"], old["scenes"], old.get("objective", "regression")) != (
            opts.config,
            opts.scenes,
            opts.objective,
        ):
            raise ValueError(
                f"{ckpt_path} was trained with another config, scene count or objective; use another --out"
            )
        net.load_state_dict(blob["net"])
        heads.load_state_dict(blob["heads"])
        optim.load_state_dict(blob["optimizer"])
        step, elapsed0 = int(blob["step"]), float(blob["elapsed_s"])

    t_gen = time.perf_counter()
    pool = [
        stream_scene(j, opts.frames_per_scene)
        for j in tqdm(range(opts.scenes), desc="scenes", disable=not progress)
    ]
    gen_s = time.perf_counter() - t_gen
    partners = [pair_table(sc.poses, opts.pairs.max_pair_distance) for sc in pool]

    def save() -> None:
        blob = {
            "net": net.state_dict(), "heads": heads.state_dict(), "optimizer": optim.state_dict(),
            "step": step, "elapsed_s": elapsed0 + time.monotonic() - t0, "options": asdict(opts),
        }  # fmt: skip
        save_atomic(blob, ckpt_path)

    def encode_augmented(sc: Any, k: int, rng: np.random.Generator) -> tuple[torch.Tensor, np.ndarray]:
        """(last-stage features, float64 world offsets from the scene centre) of an augmented frame k."""
        pts, pose = augment(sc.points[k], sc.poses[k], rng, opts.dropout, opts.jitter)
        geo = preprocess(pts, geom_cfg)
        feats = net.encode(to_tensors(geo.as_arrays(), net.input_names))[-1]
        return feats, world_targets(geo.coarse_xyz, pose, sc.centre)

    log = (out / "log.jsonl").open("a")
    bar = tqdm(total=opts.steps, initial=step, unit="step", disable=not progress, desc="pretrain")
    t0 = time.monotonic()
    net.train()
    heads.train()
    last = float("nan")
    while True:
        elapsed = elapsed0 + time.monotonic() - t0
        if budget_spent(opts, step, elapsed):
            break
        lr = lr_at(opts, step, elapsed)
        for g in optim.param_groups:
            g["lr"] = lr
        rng = np.random.default_rng([opts.seed, step])  # per step: resumes reproduce the same draws
        optim.zero_grad(set_to_none=True)
        total, stats = 0.0, []
        for _ in range(opts.batch):
            s = int(rng.integers(len(pool)))
            sc = pool[s]
            i = int(rng.integers(len(sc.points)))
            if opts.objective == "regression":
                feats, world = encode_augmented(sc, i, rng)
                target = torch.from_numpy(world.astype(np.float32))
                loss = (heads[s](feats) * sc.scale - target).abs().sum(-1).mean() / opts.batch
            else:
                near = partners[s][i]
                j = int(near[rng.integers(len(near))]) if len(near) else i
                (fa, wa), (fb, wb) = encode_augmented(sc, i, rng), encode_augmented(sc, j, rng)
                loss, st = info_nce(fa, fb, wa, wb, opts.pairs, rng)
                loss = loss / opts.batch
                stats.append(st)
            loss.backward()
            total += float(loss.detach())
        optim.step()
        step += 1
        last = total
        bar.update(1)
        record = {"step": step, "loss": total, "lr": lr, "elapsed_s": elapsed}
        if stats:
            record["top1"] = float(np.nanmean([st["top1"] for st in stats]))
            record["matches"] = float(np.mean([st["matches"] for st in stats]))
            bar.set_postfix(loss=f"{total:.2f}", top1=f"{record['top1']:.2f}", lr=f"{lr:.1e}")
        else:
            bar.set_postfix(loss=f"{total:.1f}m", lr=f"{lr:.1e}")
        log.write(json.dumps(record) + "\n")
        log.flush()
        if step % opts.ckpt_every == 0:
            save()
    bar.close()
    save()
    log.close()
    elapsed = elapsed0 + time.monotonic() - t0
    info = {
        "steps": step, "train_seconds": elapsed, "scene_generation_seconds": gen_s, "last_loss": last,
        "objective": opts.objective,
        "scenes": [sc.name for sc in pool], "scene_seeds_from": PRETRAIN_SEED, "options": asdict(opts),
    }  # fmt: skip
    enc = Encoder(model_cfg, geom_cfg, encoder_state(net), info)
    info["sha256"] = save_encoder(out / "encoder.pt", enc)
    return info
