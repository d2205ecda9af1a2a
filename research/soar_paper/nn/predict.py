"""Scan -> correspondences with a torch checkpoint (the ONNX map loader gives the same answer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from soar_paper.geometry import Correspondences, FrameGeometry, preprocess
from soar_paper.nn.checkpoint import Checkpoint, load_checkpoint


def to_tensors(
    arrays: dict[str, np.ndarray], names: list[str], device: str = "cpu"
) -> dict[str, torch.Tensor]:
    return {n: torch.from_numpy(np.ascontiguousarray(arrays[n])).to(device) for n in names}


class TorchPredictor:
    def __init__(self, checkpoint: str | Path | Checkpoint, device: str = "cpu") -> None:
        self.ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
        self.device = device
        self.model = self.ckpt.build_model().to(device)
        self.geometry_config = self.ckpt.geometry_config
        self.scene_centre = self.ckpt.scene_centre

    @torch.no_grad()
    def predict_geometry(self, geo: FrameGeometry) -> Correspondences:
        inputs = to_tensors(geo.as_arrays(), self.model.input_names, self.device)
        offsets = self.model(inputs).double().cpu().numpy()
        return Correspondences(src=geo.coarse_xyz.copy(), dst=offsets + self.scene_centre)

    def predict(self, points: np.ndarray) -> Correspondences:
        """(N, 3) sensor-frame points -> coarse points and their predicted world positions."""
        return self.predict_geometry(preprocess(points, self.geometry_config))
