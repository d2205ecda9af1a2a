"""`soar paper export` and `soar paper eval` on the bundled demo checkpoint: the package export
writes (calibrated and evaluated when given data), eval through a checkpoint or that package,
and their usage errors. The scans are synthetic, so poses are not asserted."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from test_evaluate import _write_sequence
from typer.testing import CliRunner

from soar.cli import build_app

# Exports and runs the paper network (seconds each): `make test-fast` leaves these out.
pytestmark = pytest.mark.slow

DEMO_CHECKPOINT = Path(__file__).resolve().parents[2] / "model" / "soar" / "assets" / "demo_checkpoint.pt"


def _invoke(*args: object):
    return CliRunner().invoke(build_app(), [str(a) for a in args])


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scene")
    _write_sequence(root / "01", seed=0)  # 8 frames: 3 and 7 held out with --holdout-every 4
    _write_sequence(root / "03", seed=1)
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A copy of the demo checkpoint: export writes its evaluation reports next to the checkpoint."""
    path = tmp_path_factory.mktemp("run") / DEMO_CHECKPOINT.name
    shutil.copy(DEMO_CHECKPOINT, path)
    return path


@pytest.fixture(scope="module")
def exported(scene: Path, checkpoint: Path, tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("store")
    res = _invoke(
        "paper", "export", "--checkpoint", checkpoint, "--store", store, "--map-id", "net",
        "--data", scene, "--calib-seqs", "01", "--holdout-every", "4", "--eval-seqs", "03",
        "--eval-every", "4", "--version", "v1", "--config", "demo",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "ONNX parity vs torch" in res.output and "confidence fitted on 2 held-out frames" in res.output
    assert (checkpoint.parent / "eval" / "summary.json").is_file()
    return store / "net" / "v1"


def test_export_with_data_calibrates_evaluates_and_packages(exported: Path) -> None:
    manifest = json.loads((exported / "manifest.json").read_text())
    assert manifest["map_id"] == "net" and (exported / "model.onnx").is_file()
    assert manifest["confidence"]["n_fit"] == 2  # the held-out frames of 01
    ev = manifest["evaluation"]
    assert ev["sequences"] == ["03"] and ev["every"] == 4
    assert ev["per_sequence"]["03"]["frames"] == 2  # frames 0 and 4
    assert manifest["metrics"]["frames"] == 2.0
    assert set(manifest["build_seconds"]) == {"export", "calibrate", "evaluate"}  # written while packaging
    assert manifest["sensor"] == {"preset": "test"}
    assert manifest["training"]["steps"] > 0


def test_export_without_data_packages_the_network_alone(checkpoint: Path, tmp_path: Path) -> None:
    res = _invoke("paper", "export", "--checkpoint", checkpoint, "--store", tmp_path, "--map-id", "net",
                  "--version", "v1")  # fmt: skip
    assert res.exit_code == 0, res.output
    manifest = json.loads((tmp_path / "net" / "v1" / "manifest.json").read_text())
    assert manifest["metrics"] == {} and manifest["evaluation"]["sequences"] == []
    assert manifest["confidence"]["n_fit"] == 0 and manifest["sensor"] == {}
    assert set(manifest["build_seconds"]) == {"export"}


@pytest.mark.parametrize("source", ["checkpoint", "map"])
def test_eval_through_a_checkpoint_or_a_network_map(
    source: str, scene: Path, exported: Path, tmp_path
) -> None:
    given = ["--checkpoint", DEMO_CHECKPOINT] if source == "checkpoint" else ["--map", exported.parent]
    out = tmp_path / "eval"
    res = _invoke("paper", "eval", "--data", scene, "--out", out, "--seqs", "03", "--every", "4", *given)
    assert res.exit_code == 0, res.output
    assert "paper network (own solver)" in res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sequences"]["03"]["frames"] == 2 and summary["solver"] == "own"
    assert summary[source] == str(given[1]) and summary["data"] == str(scene)


@pytest.mark.parametrize(
    ("given", "message"),
    [
        (["--checkpoint", DEMO_CHECKPOINT, "--map", "m"], "give exactly one of --checkpoint or --map"),
        ([], "give exactly one of --checkpoint or --map"),
        (["--checkpoint", DEMO_CHECKPOINT, "--solver", "x"], "--solver must be one of"),
        (["--checkpoint", "none.pt"], "none.pt: no such checkpoint file"),
        (["--map", "nomap"], "no map versions"),
        (["--checkpoint", DEMO_CHECKPOINT, "--seqs", "09"], "is not a directory"),
    ],
)
def test_eval_usage_errors(given: list, message: str, scene: Path, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # short relative paths: the messages are not wrapped
    args = ["paper", "eval", "--data", scene.name, "--out", "o", *given]
    if "--seqs" not in given:
        args += ["--seqs", "03"]
    (tmp_path / scene.name).symlink_to(scene)
    res = _invoke(*args)
    assert res.exit_code == 2 and message in res.output, res.output
