"""The per-map regression head trained on a feature buffer: shuffled mini-batches, L1 in metres.

With the encoder frozen, a step costs only the head's MLP on a batch of buffered features,
thousands of times less than a step of the whole network on one frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import nn

from soar.fastmap.buffer import FeatureBuffer
from soar.fastmap.encoder import make_head
from soar.train import lr_at


@dataclass
class HeadOptions:
    width: int = 256
    layers: int = 3
    steps: int = 1500
    minutes: float | None = None
    batch: int = 2048
    lr: float = 2e-3
    warmup_steps: int = 100
    threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch < 1 or self.layers < 1 or self.width < 1:
            raise ValueError("steps, batch, layers and width must be >= 1")


def train_head(
    buffer: FeatureBuffer, scale: float, opts: HeadOptions, progress: bool = True
) -> tuple[nn.Sequential, dict[str, float]]:
    """A head fitted to the buffer (output times ``scale`` = metres); returns it and a summary."""
    from tqdm import tqdm

    if len(buffer) == 0:
        raise ValueError("the feature buffer is empty")
    torch.set_num_threads(opts.threads)
    gen = torch.Generator().manual_seed(opts.seed)
    torch.manual_seed(opts.seed)
    head = make_head(buffer.features.shape[1], opts.width, opts.layers)
    optim = torch.optim.Adam(head.parameters(), lr=opts.lr)
    n = len(buffer)
    t0 = time.perf_counter()
    losses: list[float] = []
    bar = tqdm(range(opts.steps), desc="head", unit="step", disable=not progress)
    for step in bar:
        elapsed = time.perf_counter() - t0
        if opts.minutes and elapsed >= 60 * opts.minutes:
            break
        for g in optim.param_groups:
            g["lr"] = lr_at(opts, step, elapsed)
        idx = torch.randint(n, (min(opts.batch, n),), generator=gen)
        pred = head(buffer.features[idx].float()) * scale
        loss = (pred - buffer.targets[idx]).abs().sum(-1).mean()
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        losses.append(float(loss.detach()))
        if step % 50 == 0:
            bar.set_postfix(loss=f"{sum(losses[-50:]) / len(losses[-50:]):.2f}m")
    head.eval()
    tail = losses[-100:]
    return head, {
        "steps": len(losses),
        "seconds": time.perf_counter() - t0,
        "first_loss_m": losses[0],
        "final_loss_m": sum(tail) / len(tail),
    }


@torch.no_grad()
def buffer_error(head: nn.Module, buffer: FeatureBuffer, scale: float, batch: int = 65536) -> float:
    """Median per-point scene-coordinate error (m) of the head on a buffer."""
    errs = [
        (head(buffer.features[s : s + batch].float()) * scale - buffer.targets[s : s + batch]).norm(dim=-1)
        for s in range(0, len(buffer), batch)
    ]
    return float(torch.cat(errs).median())
