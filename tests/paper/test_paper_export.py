"""ONNX export parity and the map loader's refusal of corrupt packages."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from soar_paper.export import export_onnx, onnx_parity, synthetic_scan
from soar_paper.geometry import preprocess
from soar_paper.nn.checkpoint import load_checkpoint
from soar_paper.nn.config import named_config
from soar_paper.nn.model import SoarNet

from soar.assets import demo_scans_dir
from soar.data.sequence import open_sequence

# Builds a map or trains/exports a network: `make test-fast` leaves these out.
pytestmark = pytest.mark.slow

DEMO_CHECKPOINT = Path(__file__).resolve().parents[2] / "model" / "soar" / "assets" / "demo_checkpoint.pt"


def test_trained_map_onnx_matches_torch_within_a_millimetre(tmp_path: Path) -> None:
    """The weights of the bundled demo map, exported afresh: onnxruntime vs torch in metres."""
    ckpt = load_checkpoint(DEMO_CHECKPOINT)
    net, geom = ckpt.build_model(), ckpt.geometry_config
    result = export_onnx(net, geom, tmp_path / "m.onnx")
    assert result.parity_max_abs_m < 1e-3
    # a real held-out scan, of another size than the traced ones: the point count is dynamic
    frame = open_sequence(demo_scans_dir())[0]
    assert onnx_parity(net, tmp_path / "m.onnx", preprocess(frame.points, geom).as_arrays()) < 1e-3


@pytest.mark.parametrize("switches", [{"form": "literal"}, {"xyz_input": True}])
def test_random_network_onnx_matches_torch(switches: dict, tmp_path: Path) -> None:
    # Randomly initialised, the default form's FrameNorm standardises first-layer features whose
    # spread across tokens is tiny next to their common part, so float32 rounding is amplified
    # (torch and onnxruntime then differ by ~1e-3 m at a 150 m target scale); trained weights do
    # not have that problem (the test above). The other forms are checked at random init.
    model_cfg, geom = named_config("cpu", **switches)
    torch.manual_seed(3)
    net = SoarNet(model_cfg, geom, target_scale=150.0).eval()
    result = export_onnx(net, geom, tmp_path / "m.onnx")
    assert result.parity_max_abs_m < 1e-3
    arrays = preprocess(synthetic_scan(2222, seed=11), geom).as_arrays()
    assert onnx_parity(net, tmp_path / "m.onnx", arrays) < 1e-3
