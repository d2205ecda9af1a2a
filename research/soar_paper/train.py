"""Training loop: scene coordinate regression of the coarse points with an L1 loss.

Targets are the ground-truth world positions of each coarse point (the pose applied to the
member mean, float64) minus a scene centre stored with the model, divided by nothing: the
network's last layer is scaled by ``target_scale`` so it works at order one internally,
while the loss is computed in metres as in the paper.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from soar_paper.geometry import GeometryConfig, load_cached, preprocess
from soar_paper.nn.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from soar_paper.nn.config import ModelConfig
from soar_paper.nn.model import SoarNet
from soar_paper.nn.predict import to_tensors


class FrameSource(Protocol):
    """Frames with ground truth: ``load(i) -> (points (N,3) float32 sensor, pose (4,4) float64)``."""

    def __len__(self) -> int: ...
    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]: ...
    def pose(self, i: int) -> np.ndarray: ...
    def key(self, i: int) -> str: ...


class MemoryFrames:
    def __init__(self, frames: Sequence[tuple[np.ndarray, np.ndarray]], name: str = "mem") -> None:
        self.frames, self.name = list(frames), name

    def __len__(self) -> int:
        return len(self.frames)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.frames[i]

    def pose(self, i: int) -> np.ndarray:
        return self.frames[i][1]

    def key(self, i: int) -> str:
        return f"{self.name}-{i:06d}"


class SequenceFrames:
    """The frames of several recorded sequences (read with ``soar.data.sequence.open_sequence``)."""

    def __init__(self, paths: Sequence[str | Path], stride: int = 1) -> None:
        from soar.data.sequence import open_sequence

        self.seqs = [open_sequence(p) for p in paths]
        self.index = [(s, i) for s, seq in enumerate(self.seqs) for i in range(0, len(seq), stride)]
        self.names = [str(Path(p).resolve()) for p in paths]
        if not self.index:
            raise ValueError(f"no frames in {list(paths)}")

    def __len__(self) -> int:
        return len(self.index)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        s, j = self.index[i]
        frame = self.seqs[s][j]
        return np.asarray(frame.points, dtype=np.float32), np.asarray(frame.pose, dtype=np.float64)

    def pose(self, i: int) -> np.ndarray:
        s, j = self.index[i]
        return np.asarray(self.seqs[s].poses[j], dtype=np.float64)  # without reading the scan

    def key(self, i: int) -> str:
        s, j = self.index[i]
        return f"{hashlib.sha1(self.names[s].encode()).hexdigest()[:10]}-{j:06d}"


@dataclass
class TrainOptions:
    steps: int | None = None
    minutes: float | None = None
    lr: float = 2e-3
    warmup_steps: int = 20
    batch: int = 1  # frames per optimizer step (gradient accumulation: sizes differ per frame)
    seed: int = 0
    augment: float = 0.5  # probability that a frame gets a random yaw, point dropout and jitter
    dropout: float = 0.1
    jitter: float = 0.01
    threads: int = 2
    ckpt_every: int = 200
    cache_dir: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.steps is None and self.minutes is None:
            raise ValueError("give a step count, a time budget in minutes, or both")
        if (self.steps is not None and self.steps < 1) or (self.minutes is not None and self.minutes <= 0):
            raise ValueError("steps and minutes must be positive")
        if not 0.0 <= self.augment <= 1.0 or not 0.0 <= self.dropout < 1.0:
            raise ValueError("augment must be in [0, 1] and dropout in [0, 1)")


def geometry_key(cfg: GeometryConfig) -> str:
    return hashlib.sha1(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()[:10]


def yaw_matrix(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def world_targets(coarse_xyz: np.ndarray, pose: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Ground-truth offsets (M,3) of the coarse points from the scene centre, computed in float64."""
    return coarse_xyz @ pose[:3, :3].T + pose[:3, 3] - centre


class SampleMaker:
    """Frame i -> (network inputs, target offsets); clean frames come from the per-frame cache."""

    def __init__(self, source: FrameSource, geom: GeometryConfig, cache_dir: str | Path | None) -> None:
        self.source, self.geom = source, geom
        self.cache = Path(cache_dir) / geometry_key(geom) if cache_dir else None
        if self.cache:
            self.cache.mkdir(parents=True, exist_ok=True)
        self.memo: dict[int, tuple[dict[str, np.ndarray], np.ndarray]] = {}

    def clean(self, i: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
        if i in self.memo:
            return self.memo[i]
        path = self.cache / f"{self.source.key(i)}.npz" if self.cache else None
        if path is not None and path.exists():
            arrays, coarse = load_cached(path)
        else:
            geo = preprocess(self.source.load(i)[0], self.geom)
            arrays, coarse = geo.as_arrays(), geo.coarse_xyz
            if path is not None:
                tmp = path.with_name(path.stem + ".tmp.npz")
                geo.save(tmp)
                os.replace(tmp, path)
        if self.cache is None:
            self.memo[i] = (arrays, coarse)
        return arrays, coarse

    def augmented(
        self, i: int, rng: np.random.Generator, dropout: float, jitter: float
    ) -> tuple[dict, np.ndarray, np.ndarray]:
        """Frame i with a random yaw about the sensor's vertical axis folded into the pose, point
        dropout and jitter; the geometry is recomputed from those points, so targets computed from
        the new pose stay exact for the new coarse points."""
        points, pose = self.source.load(i)
        rot = yaw_matrix(rng.uniform(-math.pi, math.pi))
        keep = rng.random(len(points)) >= dropout
        if keep.sum() < self.geom.min_points:
            keep[:] = True
        pts = points[keep].astype(np.float64) @ rot.T + rng.normal(0.0, jitter, (int(keep.sum()), 3))
        new_pose = pose.copy()
        new_pose[:3, :3] = pose[:3, :3] @ rot.T  # R p = (R rot^T)(rot p): same world points
        geo = preprocess(pts.astype(np.float32), self.geom)
        return geo.as_arrays(), geo.coarse_xyz, new_pose


def scene_statistics(maker: SampleMaker, max_frames: int = 200) -> tuple[np.ndarray, float]:
    """(scene centre = mean world position of coarse points, target scale = half the extent)."""
    n = len(maker.source)
    idx = np.linspace(0, n - 1, min(n, max_frames)).round().astype(int)
    world = [world_targets(maker.clean(int(i))[1], maker.source.pose(int(i)), np.zeros(3)) for i in idx]
    allw = np.concatenate(world)
    centre = allw.mean(axis=0)
    lo, hi = np.percentile(allw, [1, 99], axis=0)
    return centre, float(max((hi - lo).max() / 2.0, 1.0))


def l1_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The paper's loss: per point the L1 norm of the coordinate error (metres), averaged."""
    return (pred - target).abs().sum(dim=-1).mean()


def budget_spent(opts: TrainOptions, step: int, elapsed_s: float) -> bool:
    """Whether a run has used up its step or time budget (whichever is given)."""
    return bool((opts.steps and step >= opts.steps) or (opts.minutes and elapsed_s >= 60.0 * opts.minutes))


def lr_at(opts: TrainOptions, step: int, elapsed_s: float) -> float:
    """Linear warm-up, then cosine decay over whichever budget (steps or minutes) runs out first."""
    frac = 0.0
    if opts.steps:
        frac = max(frac, step / opts.steps)
    if opts.minutes:
        frac = max(frac, elapsed_s / (60.0 * opts.minutes))
    warm = min(1.0, (step + 1) / max(opts.warmup_steps, 1))
    return opts.lr * warm * 0.5 * (1.0 + math.cos(math.pi * min(frac, 1.0)))


def train(
    source: FrameSource,
    model_cfg: ModelConfig,
    geom_cfg: GeometryConfig,
    opts: TrainOptions,
    out_dir: str | Path,
    resume: bool = False,
    on_step: Callable[[int, float, SoarNet], None] | None = None,
) -> dict[str, Any]:
    """Train (or continue) a model; writes ``out_dir/last.pt`` and ``out_dir/log.jsonl``."""
    from tqdm import tqdm

    if len(source) == 0:
        raise ValueError("no training frames")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(opts.threads)
    run = _Run.start(source, model_cfg, geom_cfg, opts, out, resume)
    log = (out / "log.jsonl").open("a") if run.rank == 0 else None
    bar = tqdm(total=opts.steps, initial=run.step, disable=not opts.progress or run.rank != 0, unit="step")
    run.t0 = time.monotonic()
    run.model.train()
    while True:
        elapsed = run.elapsed()  # once a step: the budget and the schedule read the same time
        if budget_spent(opts, run.step, elapsed):
            break
        lr = lr_at(opts, run.step, elapsed)
        total = run.train_step(lr)
        fps = run.frames_done * run.world / max(time.monotonic() - run.t0, 1e-9)
        bar.update(1)
        bar.set_postfix(loss=f"{total:.2f}m", fps=f"{fps:.2f}", lr=f"{lr:.1e}")
        if log is not None:
            log.write(json.dumps({"step": run.step, "loss_m": total, "lr": lr, "frames_per_s": fps}) + "\n")
        if on_step is not None:
            on_step(run.step, total, run.net)
        if run.rank == 0 and run.step % opts.ckpt_every == 0:
            run.save(run.elapsed())
    bar.close()
    elapsed = run.elapsed()
    if run.rank == 0:
        run.save(elapsed)
        log.close()
    if run.world > 1:
        torch.distributed.destroy_process_group()
    return run.summary(elapsed)


@dataclass
class _Run:
    """One rank's training run under way: the network, what trains it and its optimizer, this
    rank's share of the frames with the generator that orders and augments them, where the run
    started (step, time already spent) and its counters."""

    source: FrameSource
    maker: SampleMaker
    opts: TrainOptions
    model_cfg: ModelConfig
    geom_cfg: GeometryConfig
    ckpt_path: Path
    device: torch.device
    world: int
    rank: int
    centre: np.ndarray
    scale: float
    net: SoarNet
    model: torch.nn.Module  # the network, or the network in DistributedDataParallel
    optim: torch.optim.Optimizer
    rng: np.random.Generator
    mine: np.ndarray  # the frames of this rank
    step: int
    elapsed0: float
    order: list[int] = field(default_factory=list)
    t0: float = 0.0
    frames_done: int = 0
    last_loss: float = float("nan")

    @classmethod
    def start(
        cls,
        source: FrameSource,
        model_cfg: ModelConfig,
        geom_cfg: GeometryConfig,
        opts: TrainOptions,
        out: Path,
        resume: bool,
    ) -> _Run:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        device = _device(world)
        maker = SampleMaker(source, geom_cfg, opts.cache_dir)
        ckpt_path = out / "last.pt"
        ckpt, centre, scale, step, elapsed0 = _starting_point(ckpt_path, resume, model_cfg, geom_cfg, maker)
        net, optim, model = _network(model_cfg, geom_cfg, scale, device, ckpt, opts, world)
        return cls(
            source=source,
            maker=maker,
            opts=opts,
            model_cfg=model_cfg,
            geom_cfg=geom_cfg,
            ckpt_path=ckpt_path,
            device=device,
            world=world,
            rank=rank,
            centre=centre,
            scale=scale,
            net=net,
            model=model,
            optim=optim,
            # Seeded by the step too: a resumed run does not replay the orders and augmentations
            # of the steps it already took.
            rng=np.random.default_rng([opts.seed, rank, step]),
            mine=np.arange(rank, len(source), world),
            step=step,
            elapsed0=elapsed0,
        )

    def elapsed(self) -> float:
        """Seconds of training, those of the run it continues included."""
        return self.elapsed0 + time.monotonic() - self.t0

    def train_step(self, lr: float) -> float:
        """One optimizer step at learning rate ``lr`` over ``opts.batch`` frames (their gradients
        accumulated); the batch's loss in metres."""
        for g in self.optim.param_groups:
            g["lr"] = lr
        self.optim.zero_grad(set_to_none=True)
        total = 0.0
        for _ in range(self.opts.batch):
            total += self._frame_loss(self._next_frame())
        self.optim.step()
        self.step += 1
        self.frames_done += self.opts.batch
        self.last_loss = total
        return total

    def _next_frame(self) -> int:
        """The next of this rank's frames, in a fresh random order each pass over them."""
        if not self.order:
            self.order = list(self.rng.permutation(self.mine))
        return int(self.order.pop())

    def _frame_loss(self, i: int) -> float:
        """Frame ``i`` (augmented with probability ``opts.augment``) through the network, its
        gradient accumulated; its share of the batch's loss."""
        opts, pose = self.opts, self.source.pose(i)
        if self.rng.random() < opts.augment:
            arrays, coarse, pose = self.maker.augmented(i, self.rng, opts.dropout, opts.jitter)
        else:
            arrays, coarse = self.maker.clean(i)
        target = torch.from_numpy(world_targets(coarse, pose, self.centre).astype(np.float32)).to(self.device)
        pred = self.model(to_tensors(arrays, self.net.input_names, str(self.device)))
        loss = l1_loss(pred, target) / opts.batch
        loss.backward()
        return float(loss.detach())

    def save(self, elapsed: float) -> None:
        extra = {"elapsed_s": elapsed, "options": asdict(self.opts)}
        ckpt = Checkpoint(
            self.model_cfg,
            self.geom_cfg,
            self.centre,
            self.scale,
            self.net.state_dict(),
            self.step,
            self.optim.state_dict(),
            None,
            extra,
        )
        save_checkpoint(self.ckpt_path, ckpt)

    def summary(self, elapsed: float) -> dict[str, Any]:
        return {
            "step": self.step,
            "loss_m": self.last_loss,
            "elapsed_s": elapsed,
            "checkpoint": str(self.ckpt_path),
            "frames_per_s": self.frames_done * self.world / max(elapsed - self.elapsed0, 1e-9),
            "scene_centre": self.centre.tolist(),
            "target_scale": self.scale,
        }


def _device(world: int) -> torch.device:
    """This rank's device (its GPU under torchrun, else the CPU), with the process group joined
    when there are several ranks."""
    device = torch.device(
        f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
    )
    if world > 1:
        import torch.distributed as dist

        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return device


def _starting_point(
    ckpt_path: Path, resume: bool, model_cfg: ModelConfig, geom_cfg: GeometryConfig, maker: SampleMaker
) -> tuple[Checkpoint | None, np.ndarray, float, int, float]:
    """(checkpoint, scene centre, target scale, step, seconds spent) of the run: those of the
    checkpoint it continues, or a fresh start from the frames' scene statistics."""
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        if ckpt.model_config != model_cfg or ckpt.geometry_config != geom_cfg:
            raise ValueError(
                f"{ckpt_path} was trained with another configuration; drop --resume or change --out"
            )
        return ckpt, ckpt.scene_centre, ckpt.target_scale, ckpt.step, float(ckpt.extra.get("elapsed_s", 0.0))
    centre, scale = scene_statistics(maker)
    return None, centre, scale, 0, 0.0


def _network(
    model_cfg: ModelConfig,
    geom_cfg: GeometryConfig,
    scale: float,
    device: torch.device,
    ckpt: Checkpoint | None,
    opts: TrainOptions,
    world: int,
) -> tuple[SoarNet, torch.optim.Optimizer, torch.nn.Module]:
    """(network, optimizer, what trains it): initial weights drawn from ``opts.seed`` even when the
    checkpoint's then replace them (torch's generator ends in the same state either way), the
    checkpoint's weights and optimizer state when continuing, DistributedDataParallel over ranks."""
    torch.manual_seed(opts.seed)
    net = SoarNet(model_cfg, geom_cfg, scale).to(device)
    if ckpt is not None:
        net.load_state_dict(ckpt.state_dict)
    optim = torch.optim.Adam(net.parameters(), lr=opts.lr)
    if ckpt is not None and ckpt.optimizer:
        optim.load_state_dict(ckpt.optimizer)
    model: torch.nn.Module = net
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            net, device_ids=[device.index] if device.type == "cuda" else None
        )
    return net, optim, model
