"""Checkpoints that rebuild their own model: configs, scene centre and weights in one file."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from soar_paper.geometry import GeometryConfig
from soar_paper.nn.config import ModelConfig
from soar_paper.nn.model import SoarNet

FORMAT = "soar-checkpoint"
VERSION = 1


@dataclass
class Checkpoint:
    model_config: ModelConfig
    geometry_config: GeometryConfig
    scene_centre: np.ndarray  # (3,) float64 world
    target_scale: float
    state_dict: dict[str, torch.Tensor]
    step: int = 0
    optimizer: dict[str, Any] | None = None
    scheduler: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # training summary, rng state, ...

    def build_model(self) -> SoarNet:
        net = SoarNet(self.model_config, self.geometry_config, self.target_scale)
        net.load_state_dict(self.state_dict)
        return net.eval()


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> None:
    """Write atomically (temp file + rename) so an interrupted run never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "model_config": ckpt.model_config.to_dict(),
        "geometry_config": ckpt.geometry_config.to_dict(),
        "scene_centre": [float(v) for v in np.asarray(ckpt.scene_centre, dtype=np.float64)],
        "target_scale": float(ckpt.target_scale),
        "state_dict": ckpt.state_dict,
        "step": int(ckpt.step),
        "optimizer": ckpt.optimizer,
        "scheduler": ckpt.scheduler,
        "extra": ckpt.extra,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise ValueError(f"{path} is not a readable checkpoint: {exc}") from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path} is not a SOAR checkpoint")
    if blob.get("version") != VERSION:
        raise ValueError(f"{path} has checkpoint version {blob.get('version')}, this code reads {VERSION}")
    return Checkpoint(
        model_config=ModelConfig.from_dict(blob["model_config"]),
        geometry_config=GeometryConfig.from_dict(blob["geometry_config"]),
        scene_centre=np.asarray(blob["scene_centre"], dtype=np.float64),
        target_scale=float(blob["target_scale"]),
        state_dict=blob["state_dict"],
        step=int(blob["step"]),
        optimizer=blob.get("optimizer"),
        scheduler=blob.get("scheduler"),
        extra=blob.get("extra") or {},
    )
