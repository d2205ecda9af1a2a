"""Training rows of a cell map: each anchor's descriptor and its world position.

The same ``soar.geometry.descriptors`` step as serving, levelled with each frame's IMU
gravity (the ground-truth attitude where a data set records none). Augmented copies turn
the levelled scan about the vertical and shift it by a fraction of a voxel before
describing it, so the head sees the other anchor and neighbour sets a differently headed
or placed flight over the same spot would give; the descriptors themselves do not change
with yaw, the voxel grid does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from soar.geometry.descriptors import DescriptorConfig, describe_levelled, level
from soar.geometry.gravity import GravityPrior
from soar.pose.ransac4 import yaw_matrix


@dataclass
class Rows:
    features: np.ndarray  # (N, dim) float32
    world: np.ndarray  # (N, 3) float64
    frame: np.ndarray  # (N,) int64: which frame (index into the frame list) each row came from

    def __len__(self) -> int:
        return len(self.features)


def frame_gravity(frame: Any) -> np.ndarray:
    """The frame's IMU gravity, or the ground-truth pose's where the data set has none."""
    g = getattr(frame, "gravity", None)
    return np.asarray(g, dtype=np.float64) if g is not None else GravityPrior.from_pose(frame.pose).vector


def frame_rows(
    frame: Any, cfg: DescriptorConfig, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(descriptors, world positions of the anchors) of one frame; augmented when ``rng`` is given."""
    levelled, r_level = level(frame.points, frame_gravity(frame))
    back = r_level.T  # levelled -> sensor
    shift = np.zeros(3)
    if rng is not None:
        yaw = rng.uniform(-np.pi, np.pi)
        rz = yaw_matrix(np.array(yaw))
        shift = rng.uniform(0, cfg.neighbour_voxel, 3)
        levelled = levelled @ rz.T + shift
        back = r_level.T @ rz.T  # undo the turn (rz^-1 = rz^T), then the levelling
    anchors, feats, _ = describe_levelled(levelled, cfg)
    pose = np.asarray(frame.pose, dtype=np.float64)
    sensor = (anchors - shift) @ back.T
    world = sensor @ pose[:3, :3].T + pose[:3, 3]
    return feats, world


def extract_rows(
    frames: Sequence[Any], cfg: DescriptorConfig, copies: int = 1, seed: int = 0, progress: bool = True
) -> Rows:
    """Rows of every frame: one clean pass plus ``copies - 1`` augmented ones."""
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    feats, world, index = [], [], []
    total = len(frames) * copies
    with tqdm(total=total, desc="descriptors", unit="frame", disable=not progress, leave=False) as bar:
        for c in range(copies):
            for i in range(len(frames)):
                try:
                    f, w = frame_rows(frames[i], cfg, rng if c > 0 else None)
                except ValueError:
                    bar.update(1)
                    continue  # a frame with too few anchors teaches nothing
                feats.append(f)
                world.append(w)
                index.append(np.full(len(f), i, dtype=np.int64))
                bar.update(1)
    if not feats:
        raise ValueError("no training frame gave anchors")
    return Rows(np.concatenate(feats), np.concatenate(world), np.concatenate(index))
