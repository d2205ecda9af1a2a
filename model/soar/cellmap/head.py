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
from dataclasses import asdict, dataclass, field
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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class HeadTraining:
    minutes: float = 3.0
    max_epochs: int = 40
    batch: int = 1024
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    threads: int = 2
    seed: int = 0
    label_smoothing: float = 0.05
    log: dict[str, Any] = field(default_factory=dict)


class CellHead(nn.Module):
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
        layers: list[nn.Module] = []
        d = dim_in
        for _ in range(cfg.layers):
            layers += [nn.Linear(d, cfg.width), nn.LayerNorm(cfg.width), nn.ReLU()]
            d = cfg.width
        self.body = nn.Sequential(*layers)
        self.classify = nn.Linear(cfg.width, num_cells)
        self.embed = nn.Embedding(num_cells, cfg.width)
        nn.init.normal_(self.embed.weight, std=0.1)
        self.offset = nn.Sequential(nn.Linear(cfg.width, cfg.width), nn.ReLU(), nn.Linear(cfg.width, 3))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.body((x - self.feat_mean) / self.feat_std)

    def offsets_for(self, h: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """Offsets (in cell sizes) for cells (..., ) given features h broadcastable to them."""
        return self.offset(torch.relu(h + self.embed(cells)))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(xyz (M, K, 3) relative to the scene centre, probabilities (M, K))."""
        h = self.features(x)
        prob = torch.softmax(self.classify(h), dim=-1)
        p, cells = torch.topk(prob, self.cfg.top_k, dim=-1)
        off = self.offsets_for(h[:, None, :], cells)
        xyz = self.cell_ref[cells] + off * self.cell_size
        return xyz, p


def _lr_at(step: int, progress: float, warmup: int, lr: float) -> float:
    """Linear warm-up over ``warmup`` steps, then a cosine over ``progress`` in [0, 1]."""
    if step < warmup:
        return lr * (step + 1) / warmup
    frac = min(1.0, max(0.0, progress))
    return lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))


def train_head(
    features: np.ndarray,
    classes: np.ndarray,
    offsets: np.ndarray,
    head: CellHead,
    opts: HeadTraining,
    progress: bool = True,
) -> dict[str, Any]:
    """Train ``head`` in place on (features, true class, true offset) rows; returns a log.

    The budget is wall-clock time and the cosine schedule runs on the elapsed share of it (or of
    ``max_epochs``, whichever is further), so it ends when the time does however the machine's
    speed changes on the way (a busy machine gives fewer steps, never a schedule cut short).
    """
    from tqdm import tqdm

    torch.manual_seed(opts.seed)
    torch.set_num_threads(opts.threads)
    x = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))
    y = torch.from_numpy(np.ascontiguousarray(classes, dtype=np.int64))
    o = torch.from_numpy(np.ascontiguousarray(offsets, dtype=np.float32))
    n = len(x)
    steps_per_epoch = max(1, n // opts.batch)
    opt = torch.optim.AdamW(head.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    ce = nn.CrossEntropyLoss(label_smoothing=opts.label_smoothing)
    gen = torch.Generator().manual_seed(opts.seed)
    budget = opts.minutes * 60.0
    cap = steps_per_epoch * opts.max_epochs
    step, epoch = 0, 0
    log: dict[str, Any] = {"rows": n, "epochs": 0, "steps": 0}
    bar = tqdm(total=int(budget), desc="head", unit="s", disable=not progress, leave=False)
    head.train()
    t0 = time.perf_counter()
    loss_c = loss_o = torch.zeros(())
    done = False
    while not done:
        perm = torch.randperm(n, generator=gen)
        for b in range(steps_per_epoch):
            idx = perm[b * opts.batch : (b + 1) * opts.batch]
            frac = max(step / cap, (time.perf_counter() - t0) / budget)
            for g in opt.param_groups:
                g["lr"] = _lr_at(step, frac, opts.warmup, opts.lr)
            h = head.features(x[idx])
            loss_c = ce(head.classify(h), y[idx])
            loss_o = (head.offsets_for(h, y[idx]) - o[idx]).abs().sum(dim=1).mean()
            loss = loss_c + head.cfg.offset_weight * loss_o
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            elapsed = time.perf_counter() - t0
            if step % 50 == 0:
                bar.n = min(int(elapsed), int(budget))
                bar.set_postfix(step=step, ce=f"{loss_c.item():.2f}", off=f"{loss_o.item():.3f}")
            if step >= cap or elapsed > budget:
                done = True
                break
        epoch += 1
    bar.close()
    head.eval()
    log.update(
        {
            "epochs": round(step / steps_per_epoch, 2),
            "steps": step,
            "seconds": time.perf_counter() - t0,
            "final_ce": float(loss_c.item()),
            "final_offset_l1": float(loss_o.item()),
        }
    )
    return log


@torch.no_grad()
def topk_hit_rate(head: CellHead, features: np.ndarray, classes: np.ndarray) -> dict[str, float]:
    """Share of rows whose true cell is the top-1 / among the top-k predictions."""
    head.eval()
    x = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))
    logits = head.classify(head.features(x))
    top = torch.topk(logits, head.cfg.top_k, dim=-1).indices.numpy()
    y = np.asarray(classes)
    return {
        "top1": float((top[:, 0] == y).mean()),
        f"top{head.cfg.top_k}": float((top == y[:, None]).any(1).mean()),
    }
