"""The feature buffer: encoder features of every coarse point of the training frames, with targets.

Features are stored in float16 (half the memory; the head sees them as float32) next to the
float32 target offsets from the scene centre. The first pass reads the clean frames, each
further pass an augmented copy (random yaw, dropout, jitter: the serialization and windows
change with yaw, so the features do too, and test flights come at any heading).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from soar.geometry import GeometryConfig, preprocess
from soar.nn.checkpoint import save_atomic
from soar.train import augment, world_targets


@dataclass
class FeatureBuffer:
    features: torch.Tensor  # (K, C) float16
    targets: torch.Tensor  # (K, 3) float32 offsets from the scene centre, metres
    frames: torch.Tensor  # (K,) int32 source frame of each row

    def __len__(self) -> int:
        return len(self.features)

    def save(self, path: str | Path) -> None:
        save_atomic({"features": self.features, "targets": self.targets, "frames": self.frames}, path)

    @classmethod
    def load(cls, path: str | Path) -> FeatureBuffer:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        return cls(blob["features"], blob["targets"], blob["frames"])


def scene_centre(source: object, geom: GeometryConfig, max_frames: int = 60) -> tuple[np.ndarray, float]:
    """(mean world position of the coarse points, half their 1-99 % extent) over some frames."""
    n = len(source)
    idx = np.linspace(0, n - 1, min(n, max_frames)).round().astype(int)
    world = []
    for i in idx:
        pts, pose = source.load(int(i))
        world.append(world_targets(preprocess(pts, geom).coarse_xyz, pose, np.zeros(3)))
    allw = np.concatenate(world)
    lo, hi = np.percentile(allw, [1, 99], axis=0)
    return allw.mean(axis=0), float(max((hi - lo).max() / 2.0, 1.0))


@torch.no_grad()
def extract_buffer(
    net: torch.nn.Module,
    source: object,
    centre: np.ndarray,
    *,
    copies: int = 1,
    seed: int = 0,
    dropout: float = 0.1,
    jitter: float = 0.01,
    progress: bool = True,
) -> FeatureBuffer:
    """Run the encoder over ``copies`` passes of the source's frames (pass 0 clean)."""
    from tqdm import tqdm

    from soar.nn.predict import to_tensors

    if copies < 1:
        raise ValueError("copies must be >= 1")
    if len(source) == 0:
        raise ValueError("no frames to fill the buffer from")
    geom = net.geom
    feats, targets, frames = [], [], []
    total = copies * len(source)
    bar = tqdm(total=total, desc="features", unit="frame", disable=not progress)
    for c in range(copies):
        for i in range(len(source)):
            pts, pose = source.load(i)
            if c > 0:
                pts, pose = augment(pts, pose, np.random.default_rng([seed, c, i]), dropout, jitter)
            geo = preprocess(pts, geom)
            f = net.head_features(to_tensors(geo.as_arrays(), net.input_names))
            feats.append(f.to(torch.float16))
            targets.append(torch.from_numpy(world_targets(geo.coarse_xyz, pose, centre).astype(np.float32)))
            frames.append(torch.full((len(f),), i, dtype=torch.int32))
            bar.update(1)
    bar.close()
    return FeatureBuffer(torch.cat(feats), torch.cat(targets), torch.cat(frames))
