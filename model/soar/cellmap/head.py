"""The map's head (torch): descriptors -> top-k world cells with an offset each.

An MLP reads an anchor's descriptor and scores every world cell of the scene; the offset
branch is conditioned on the cell (its learned embedding added to the anchor's features),
so each of the top-k hypotheses gets an offset of its own without a per-cell output layer
(which would cost 3 x cells x width weights). Training conditions the offset on the true
cell; inference on each of the top-k predicted ones. The graph ends in world coordinates
relative to the scene centre, so the exported ONNX model is the whole map.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import nn


@dataclass
class HeadConfig:
    width: int = 384
    layers: int = 4
    top_k: int = 3
    offset_weight: float = 1.0
    # Numbers per cell code (0: a width-wide classifier row and embedding per cell); see CellHead.
    cell_dim: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# Training steps of a default build. Idle-machine builds of the 320 m scenes (1,250-1,290 cells,
# 553 k rows) trained 5,842-6,805 steps in the old 4-minute budget; docs/scale.md has the
# measurement of held-out accuracy against steps behind this number.
DEFAULT_STEPS = 6000
# A build's steps follow its data: the passes over the rows those 320 m builds make
# (6,000 x 1,024 / 553 k = 11.1), capped at DEFAULT_STEPS (larger maps keep today's training)
# and at least MIN_STEPS (the warm-up and the cosine need room). ~100 frames of a small scene:
# about 1,700 steps instead of 6,000.
EPOCHS = 11.12
MIN_STEPS = 1000


def steps_for(rows: int, batch: int) -> int:
    """The head's steps for ``rows`` training rows (``HeadTraining.steps`` 0: follow the data)."""
    return int(min(DEFAULT_STEPS, max(MIN_STEPS, math.ceil(EPOCHS * rows / batch))))


@dataclass
class HeadTraining:
    """How the head trains: a number of steps (0: ``steps_for`` the rows) from a seed, so a
    build's result does not depend on how busy its machine is. ``max_minutes`` is only a
    safety cap: a run it cuts short is recorded as such (``cut_short``) and warned about."""

    steps: int = 0
    max_minutes: float = 60.0
    batch: int = 1024
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    # torch's thread count while training: fixed (not "all cores") so the same seed gives the
    # same weights on a machine with more cores too.
    threads: int = 2
    seed: int = 0
    label_smoothing: float = 0.05
    # Cells scored per step besides the batch's own (sampled softmax); 0 = every cell. Makes a
    # step's cost independent of the number of cells (docs/scale.md).
    sampled_cells: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class CellHead(nn.Module):
    """Descriptor -> features (MLP) -> a score per cell and, per chosen cell, an offset.

    Two layouts of the per-cell weights. ``cell_dim == 0``: a width-wide classifier row and a
    width-wide embedding per cell (2 x width numbers a cell). ``cell_dim > 0``: one code of
    ``cell_dim`` numbers (+ a bias) per cell, shared by the classifier (a score is the code's dot
    product with the anchor's query) and by the offset branch (the code lifted to the width);
    the per-cell cost falls by 2 x width / (cell_dim + 1).
    """

    # Buffers (register_buffer), declared for the type checker.
    feat_mean: torch.Tensor
    feat_std: torch.Tensor
    cell_ref: torch.Tensor

    def __init__(
        self,
        dim_in: int,
        num_cells: int,
        cell_ref: np.ndarray,
        cell_size: float,
        feat_mean: np.ndarray,
        feat_std: np.ndarray,
        cfg: HeadConfig,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.register_buffer("feat_mean", torch.as_tensor(feat_mean, dtype=torch.float32))
        self.register_buffer("feat_std", torch.as_tensor(feat_std, dtype=torch.float32))
        self.register_buffer("cell_ref", torch.as_tensor(cell_ref, dtype=torch.float32))
        self.cell_size = float(cell_size)
        self.num_cells = int(num_cells)
        layers: list[nn.Module] = []
        d = dim_in
        for _ in range(cfg.layers):
            layers += [nn.Linear(d, cfg.width), nn.LayerNorm(cfg.width), nn.ReLU()]
            d = cfg.width
        self.body = nn.Sequential(*layers)
        if cfg.cell_dim > 0:
            self.query = nn.Linear(cfg.width, cfg.cell_dim)
            self.codes = nn.Parameter(torch.randn(num_cells, cfg.cell_dim) * 0.1)
            self.code_bias = nn.Parameter(torch.zeros(num_cells))
            self.lift = nn.Linear(cfg.cell_dim, cfg.width)
        else:
            self.classify = nn.Linear(cfg.width, num_cells)
            self.embed = nn.Embedding(num_cells, cfg.width)
            nn.init.normal_(self.embed.weight, std=0.1)
        self.offset = nn.Sequential(nn.Linear(cfg.width, cfg.width), nn.ReLU(), nn.Linear(cfg.width, 3))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.body((x - self.feat_mean) / self.feat_std)

    def cell_logits(self, h: torch.Tensor, cells: torch.Tensor | None = None) -> torch.Tensor:
        """Scores (M, C) of every cell, or (M, len(cells)) of the given ones (sampled softmax)."""
        if self.cfg.cell_dim > 0:
            # linear (q W^T + b) rather than q @ codes.T: the ONNX export then reads the one
            # code table (Gemm, transB) instead of storing a transposed copy beside it.
            q = self.query(h)
            if cells is None:
                return nn.functional.linear(q, self.codes, self.code_bias)
            return nn.functional.linear(q, self.codes[cells], self.code_bias[cells])
        if cells is None:
            return self.classify(h)
        return h @ self.classify.weight[cells].T + self.classify.bias[cells]

    def cell_embedding(self, cells: torch.Tensor) -> torch.Tensor:
        """(..., width) conditioning of the offset branch on each cell."""
        if self.cfg.cell_dim > 0:
            return self.lift(self.codes[cells])
        return self.embed(cells)

    def offsets_for(self, h: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """Offsets (in cell sizes) for cells (..., ) given features h broadcastable to them."""
        return self.offset(torch.relu(h + self.cell_embedding(cells)))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(xyz (M, K, 3) relative to the scene centre, probabilities (M, K))."""
        h = self.features(x)  # (M, width)
        prob = torch.softmax(self.cell_logits(h), dim=-1)  # (M, C)
        p, cells = torch.topk(prob, self.cfg.top_k, dim=-1)  # (M, K)
        off = self.offsets_for(h[:, None, :], cells)  # (M, K, 3)
        xyz = self.cell_ref[cells] + off * self.cell_size
        return xyz, p


def _lr_at(step: int, steps: int, warmup: int, lr: float) -> float:
    """Linear warm-up over ``warmup`` steps, then a cosine down to 5 % at ``steps``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    frac = min(1.0, (step - warmup) / max(1, steps - warmup))
    return lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))


@contextmanager
def _reproducible(threads: int) -> Iterator[None]:
    """Fixed thread count and deterministic kernels while training; the caller's settings after."""
    old_threads, old_det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(old_det)
        torch.set_num_threads(old_threads)


def _batch_targets(
    head: CellHead, h: torch.Tensor, y: torch.Tensor, sampled: int, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """(logits, targets) of one batch: over every cell, or over the batch's cells plus ``sampled``
    uniformly drawn ones (sampled softmax: the step's cost no longer grows with the cells)."""
    if sampled <= 0 or sampled >= head.num_cells:
        return head.cell_logits(h), y
    negatives = torch.randint(head.num_cells, (sampled,), generator=gen)
    cells, inverse = torch.unique(torch.cat([y, negatives]), return_inverse=True)
    return head.cell_logits(h, cells), inverse[: len(y)]


@dataclass
class _HeadRun:
    """One training run of the head: the rows as tensors, the optimizer, the loss, the seeded batch
    generator and where the run stands (steps taken, the last batch's two losses)."""

    head: CellHead
    opts: HeadTraining
    x: torch.Tensor
    y: torch.Tensor
    o: torch.Tensor
    opt: torch.optim.Optimizer
    ce: nn.Module
    gen: torch.Generator
    step: int = 0
    loss_c: torch.Tensor = field(default_factory=lambda: torch.zeros(()))
    loss_o: torch.Tensor = field(default_factory=lambda: torch.zeros(()))

    @classmethod
    def start(
        cls,
        features: np.ndarray,
        classes: np.ndarray,
        offsets: np.ndarray,
        head: CellHead,
        opts: HeadTraining,
    ) -> _HeadRun:
        return cls(
            head,
            opts,
            torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32)),
            torch.from_numpy(np.ascontiguousarray(classes, dtype=np.int64)),
            torch.from_numpy(np.ascontiguousarray(offsets, dtype=np.float32)),
            torch.optim.AdamW(head.parameters(), lr=opts.lr, weight_decay=opts.weight_decay),
            nn.CrossEntropyLoss(label_smoothing=opts.label_smoothing),
            torch.Generator().manual_seed(opts.seed),
        )

    @property
    def steps_per_epoch(self) -> int:
        return max(1, len(self.x) // self.opts.batch)

    def going(self, t0: float) -> bool:
        """Steps left to take and the time cap not reached."""
        return self.step < self.opts.steps and time.perf_counter() - t0 <= self.opts.max_minutes * 60.0

    def epoch(self, t0: float, bar: Any) -> None:
        """One pass over the rows in a fresh order from the run's generator (stopping early at the
        step count or the time cap). The order draw comes before the batches' sampled cells: the
        generator's sequence, and so the weights, depend on it."""
        perm = torch.randperm(len(self.x), generator=self.gen)
        batch = self.opts.batch
        for b in range(self.steps_per_epoch):
            if not self.going(t0):
                break
            self.train_step(perm[b * batch : (b + 1) * batch])
            if self.step % 50 == 0:
                bar.update(50)
                bar.set_postfix(ce=f"{self.loss_c.item():.2f}", off=f"{self.loss_o.item():.3f}")

    def train_step(self, idx: torch.Tensor) -> None:
        """One optimizer step on the rows ``idx``: cell classification plus the offset's L1."""
        head, opts = self.head, self.opts
        for g in self.opt.param_groups:
            g["lr"] = _lr_at(self.step, opts.steps, opts.warmup, opts.lr)
        h = head.features(self.x[idx])
        logits, target = _batch_targets(head, h, self.y[idx], opts.sampled_cells, self.gen)
        self.loss_c = self.ce(logits, target)
        self.loss_o = (head.offsets_for(h, self.y[idx]) - self.o[idx]).abs().sum(dim=1).mean()
        loss = self.loss_c + head.cfg.offset_weight * self.loss_o
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1

    def log(self, seconds: float) -> dict[str, Any]:
        opts, step = self.opts, self.step
        return {
            "rows": len(self.x),
            "epochs": round(step / self.steps_per_epoch, 2),
            "steps": step,
            "steps_planned": opts.steps,
            "cut_short": step < opts.steps,
            "max_minutes": opts.max_minutes,
            "seconds": seconds,
            "steps_per_s": step / seconds if seconds > 0 else None,
            "threads": opts.threads,
            "seed": opts.seed,
            "sampled_cells": opts.sampled_cells,
            "final_ce": float(self.loss_c.item()),
            "final_offset_l1": float(self.loss_o.item()),
        }


def train_head(
    features: np.ndarray,
    classes: np.ndarray,
    offsets: np.ndarray,
    head: CellHead,
    opts: HeadTraining,
    progress: bool = True,
) -> dict[str, Any]:
    """Train ``head`` in place on (features, true class, true offset) rows; returns a log.

    ``opts.steps`` steps, the cosine schedule over them, batches drawn from ``opts.seed``, on a
    fixed thread count with deterministic kernels: the same rows and seed give the same
    weights however busy the machine is. ``opts.max_minutes`` only guards against a run that
    would never end; when it stops training early the log says ``cut_short`` and a warning
    is printed.
    """
    from tqdm import tqdm

    if opts.steps == 0:
        opts = replace(opts, steps=steps_for(len(features), opts.batch))
    if opts.steps < 1 or opts.max_minutes <= 0:
        raise ValueError(
            f"head training needs steps >= 1 and max_minutes > 0, got {opts.steps}, {opts.max_minutes}"
        )
    run = _HeadRun.start(features, classes, offsets, head, opts)
    head.train()
    with (
        _reproducible(opts.threads),
        tqdm(total=opts.steps, desc="head", unit="step", disable=not progress, leave=False) as bar,
    ):
        t0 = time.perf_counter()
        while run.going(t0):
            run.epoch(t0, bar)
        seconds = time.perf_counter() - t0
    head.eval()
    log = run.log(seconds)
    if log["cut_short"]:
        warnings.warn(
            f"head training stopped by its {opts.max_minutes:g}-minute cap after {run.step} of {opts.steps} "
            "steps: this map is not the one its seed defines (raise --max-minutes)",
            RuntimeWarning,
            stacklevel=2,
        )
    return log


@torch.no_grad()
def topk_hit_rate(head: CellHead, features: np.ndarray, classes: np.ndarray) -> dict[str, float]:
    """Share of rows whose true cell is the top-1 / among the top-k predictions."""
    head.eval()
    x = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))
    # In chunks: all rows' logits at once are rows x cells floats (16 GB for a 2 km tile's
    # 400 k rows and 10 k cells, which killed a build); a chunk's are at most 0.5 GB.
    chunk = max(1, (1 << 27) // max(1, head.num_cells))
    parts = [
        torch.topk(head.cell_logits(head.features(x[i : i + chunk])), head.cfg.top_k, dim=-1).indices
        for i in range(0, len(x), chunk)
    ]
    top = torch.cat(parts).numpy() if parts else np.zeros((0, head.cfg.top_k), dtype=np.int64)
    y = np.asarray(classes)
    return {
        "top1": float((top[:, 0] == y).mean()),
        f"top{head.cfg.top_k}": float((top == y[:, None]).any(1).mean()),
    }
