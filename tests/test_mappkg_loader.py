"""The loader on a real cell map package: localize, refuse corrupt files, pick the newest valid version."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support.maps import make_tiny_map

from soar.assets import demo_scans_dir
from soar.data.sequence import open_sequence
from soar.mappkg import MapError, load_map, load_newest, open_map
from soar.warmup import synthetic_scan


def test_tiny_map_localizes_through_the_loader(tmp_path: Path) -> None:
    path = make_tiny_map(tmp_path, "tiny", version="v1")
    model = load_map(path)
    assert (model.map_id, model.version) == ("tiny", "v1")
    result = model.localize(synthetic_scan(3000, seed=5))
    assert result.pose.shape == (4, 4) and result.pose.dtype == np.float64
    assert result.num_correspondences > 0
    assert 0.0 <= result.confidence <= 1.0
    assert {"preprocess_ms", "inference_ms", "solver_ms"} <= set(result.timings)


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
        (np.full((500, 3), np.nan), "0 finite returns"),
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
    assert out["status"] == "localized"
    bad = CliRunner().invoke(build_app(), ["localize", str(scan), "--map", str(tmp_path / "none")])
    assert bad.exit_code == 2
    # No pose one may act on: a non-zero exit, so `soar localize ... && fly` does not fly.
    noise = tmp_path / "noise.npy"
    np.save(noise, np.random.default_rng(0).uniform(-60, 60, (3000, 3)).astype(np.float32))
    lost = CliRunner().invoke(build_app(), ["localize", str(noise), "--json"])
    assert lost.exit_code in (3, 4) and json.loads(lost.stdout)["status"] in ("failed", "uncertain")
