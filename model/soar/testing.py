"""Real, tiny map packages for tests and local experiments.

``make_tiny_map`` exports a small randomly initialised SoarNet through the real export
path (ONNX + manifest + checksum), so service and client tests exercise the same loader,
preprocessing, inference and solver as production, in seconds. Its poses are meaningless:
it is for behaviour, not accuracy (the bundled demo map is the trained one).
"""

from __future__ import annotations

import shutil
import tempfile
from functools import lru_cache
from pathlib import Path

from soar.mappkg import read_manifest, write_map_package

TINY_LIMITS = {"min_points": 50, "max_points": 200_000}


@lru_cache(maxsize=1)
def _tiny_package() -> Path:
    """Export once per process; later maps copy the same graph under new ids and versions."""
    import numpy as np
    import torch

    from soar.export import export_map
    from soar.geometry import GeometryConfig
    from soar.nn.config import ModelConfig
    from soar.nn.model import SoarNet

    model_cfg = ModelConfig(
        init_dim=16,
        init_heads=2,
        dims=(16, 16, 16),
        heads=(2, 2, 2),
        blocks=(1, 1, 1),
        pos_dim=4,
        token_hidden=8,
        head_width=32,
        head_layers=2,
    )
    geom = GeometryConfig(
        voxel_size=0.3, half_windows=(2, 2, 2, 2), orders_per_level=model_cfg.orders_per_level()
    )
    torch.manual_seed(0)
    net = SoarNet(model_cfg, geom, target_scale=50.0).eval()
    root = Path(tempfile.mkdtemp(prefix="soar-tiny-"))
    path, _ = export_map(
        net,
        geom,
        np.array([0.0, 0.0, 0.0]),
        root,
        "tiny",
        config_name="tiny",
        sensor={"preset": "test", "min_range": 0.5, "max_range": 150.0},
        limits=TINY_LIMITS,
        version="v0",
    )
    return path


def make_tiny_map(store: Path, map_id: str = "tiny", version: str | None = None) -> Path:
    """Write a tiny real map package into ``store/map_id/<version>``; returns its directory."""
    src = _tiny_package()
    manifest = read_manifest(src)
    manifest["map_id"] = map_id
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "model.onnx"
        shutil.copyfile(src / "model.onnx", model)
        return write_map_package(Path(store), manifest, model, version=version)
