"""ONNX export parity and the map loader's refusal of corrupt packages."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from soar.assets import demo_scans_dir
from soar.data.sequence import open_sequence
from soar.mappkg import MapError, load_map, load_newest, open_map
from soar.paper.export import export_onnx, onnx_parity, synthetic_scan
from soar.paper.geometry import preprocess
from soar.paper.nn.checkpoint import load_checkpoint
from soar.paper.nn.config import named_config
from soar.paper.nn.model import SoarNet
from soar.testing import make_tiny_map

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


def test_tiny_map_localizes_through_the_loader(tmp_path: Path) -> None:
    path = make_tiny_map(tmp_path, "tiny", version="v1")
    model = load_map(path)
    assert (model.map_id, model.version) == ("tiny", "v1")
    result = model.localize(synthetic_scan(3000, seed=5))
    assert result.pose.shape == (4, 4) and result.pose.dtype == np.float64
    assert result.num_correspondences > 0
    assert 0.0 <= result.confidence <= 1.0
    assert set(result.timings) == {"preprocess_ms", "inference_ms", "solver_ms"}


def test_corrupt_model_is_refused(tmp_path: Path) -> None:
    path = make_tiny_map(tmp_path, "tiny", version="v1")
    blob = bytearray((path / "model.onnx").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (path / "model.onnx").write_bytes(bytes(blob))
    with pytest.raises(MapError, match="checksum mismatch"):
        load_map(path)


def test_corrupt_manifest_is_refused(tmp_path: Path) -> None:
    path = make_tiny_map(tmp_path, "tiny", version="v1")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["model"]["inputs"] = manifest["model"]["inputs"][:-1]
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(MapError, match="graph inputs do not match"):
        load_map(path)
    (path / "manifest.json").write_text("{}")
    with pytest.raises(MapError, match="missing field"):
        load_map(path)


def test_newest_valid_version_is_served(tmp_path: Path) -> None:
    make_tiny_map(tmp_path, "tiny", version="v1")
    broken = make_tiny_map(tmp_path, "tiny", version="v2")
    (broken / "model.onnx").write_bytes(b"not a model")
    assert load_newest(tmp_path, "tiny").version == "v1"


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((0, 3)), "empty"),
        (np.zeros((10, 3)), "at least"),
        (np.full((500, 3), np.nan), "NaN"),
        (np.zeros((500, 2)), "shape"),
    ],
)
def test_bad_scans_raise_value_errors(tmp_path: Path, points: np.ndarray, message: str) -> None:
    model = load_map(make_tiny_map(tmp_path, "tiny", version="v1"))
    with pytest.raises(ValueError, match=message):
        model.localize(points)


def test_open_map_takes_a_version_or_the_newest_valid_one(tmp_path: Path) -> None:
    first = make_tiny_map(tmp_path, "tiny", version="v1")
    broken = make_tiny_map(tmp_path, "tiny", version="v2")
    (broken / "model.onnx").write_bytes(b"not a model")
    assert open_map(tmp_path / "tiny").version == "v1"
    assert open_map(first).version == "v1"
    with pytest.raises(MapError):
        open_map(tmp_path / "none")


def test_localize_cli_prints_the_pose_as_json(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from soar.cli import build_app

    scan = tmp_path / "scan.npy"
    np.save(scan, open_sequence(demo_scans_dir())[0].points)
    result = CliRunner().invoke(build_app(), ["localize", str(scan), "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["map_id"] == "demo" and len(out["translation"]) == 3
    assert {"inlier_ratio", "confidence", "timings_ms"} <= set(out)
    bad = CliRunner().invoke(build_app(), ["localize", str(scan), "--map", str(tmp_path / "none")])
    assert bad.exit_code == 2
