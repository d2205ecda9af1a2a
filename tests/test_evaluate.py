"""Evaluation on a tiny synthetic sequence through the real code path (disk, solver, metrics, files)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from soar.data.native import SequenceWriter
from soar.data.sequence import open_sequence
from soar.evaluate import evaluate_sequence, run_evaluation
from soar.mappkg import Localization
from soar.pose import Confidence, RansacParams, solve_pose


class _Correspondences:
    def __init__(self, src: np.ndarray, dst: np.ndarray) -> None:
        self.src, self.dst = src, dst


class GroundTruthPredictor:
    """Ground-truth scene coordinates of a subsample, plus noise and a share of outliers.

    The true pose is looked up by the scan's first point (each scan starts with a unique marker).
    """

    def __init__(self, poses: dict[float, np.ndarray], noise: float = 0.1, outliers: float = 0.5) -> None:
        self.poses, self.noise, self.outliers = poses, noise, outliers
        self.rng = np.random.default_rng(0)

    def predict(self, points: np.ndarray) -> _Correspondences:
        pose = self.poses[round(float(points[0, 0]), 3)]
        src = points[1::4].astype(np.float64)
        dst = src @ pose[:3, :3].T + pose[:3, 3] + self.rng.normal(0, self.noise, src.shape)
        k = int(self.outliers * len(src))
        dst[:k] = self.rng.uniform(dst.min(0), dst.max(0), (k, 3))
        return _Correspondences(src, dst)

    def localize(self, points: np.ndarray, *, gravity=None, gravity_mode: str = "auto", seed: int = 0):
        """What ``MapModel.localize`` answers, from these correspondences and the real 6-DoF solver."""
        corr = self.predict(points)
        res = solve_pose(corr.src, corr.dst, RansacParams(), seed=seed)
        return Localization(
            success=bool(res.success),
            pose=res.pose,
            num_points=len(points),
            num_correspondences=res.num_correspondences,
            num_inliers=res.num_inliers,
            inlier_ratio=res.inlier_ratio,
            confidence=0.0,
            timings={"solver_ms": 1.0},
            stats=dict(res.stats),
            gravity_source="request" if gravity is not None else gravity_mode,
        )


def _write_sequence(path: Path, frames: int = 8, seed: int = 0) -> dict[float, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = {}
    with SequenceWriter(path, {"preset": "test"}) as w:
        for i in range(frames):
            yaw = 0.3 * i
            pose = np.eye(4)
            pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
            pose[:3, 3] = [10.0 * i, 5.0 * i, 60.0]
            pts = rng.uniform([-40, -40, -60], [40, 40, -50], (800, 3)).astype(np.float32)
            pts[0] = [1000.0 + i + seed * 100, 0, 0]  # marker for the predictor
            poses[round(float(pts[0, 0]), 3)] = pose
            w.add(pts, pose, timestamp=0.1 * i)
    return poses


def test_evaluate_sequence_perfect_predictor(tmp_path: Path) -> None:
    poses = _write_sequence(tmp_path / "03")
    seq = open_sequence(tmp_path / "03")
    summary, frames = evaluate_sequence(GroundTruthPredictor(poses), seq, progress=False)
    assert summary["sr"] == 1.0 and summary["recall_5m"] == 1.0 and summary["frames"] == 8
    assert summary["median_t_m"] < 0.1 and summary["rre_deg"] < 0.5
    f = frames[3]
    assert f["index"] == 3 and f["timestamp"] == pytest.approx(0.3)
    assert f["success"] and 0.3 < f["inlier_ratio"] < 0.6 and f["num_inliers"] > 50
    assert np.allclose(f["gt_pose"], seq[3].pose)
    assert set(f["timings_ms"]) == {"predict", "solver", "total"}


def test_every_and_outlier_only_predictor(tmp_path: Path) -> None:
    poses = _write_sequence(tmp_path / "04")
    seq = open_sequence(tmp_path / "04")
    summary, frames = evaluate_sequence(
        GroundTruthPredictor(poses, outliers=1.0), seq, every=3, progress=False
    )
    assert [f["index"] for f in frames] == [0, 3, 6]
    assert summary["sr"] == 0.0 and summary["frames"] == 3


def test_run_evaluation_writes_files_and_calibration(tmp_path: Path) -> None:
    poses = {**_write_sequence(tmp_path / "03", seed=0), **_write_sequence(tmp_path / "04", seed=1)}
    seqs = [open_sequence(tmp_path / n) for n in ("03", "04")]
    out = tmp_path / "eval"
    summary = run_evaluation(GroundTruthPredictor(poses), seqs, out, progress=False)
    assert set(summary["sequences"]) == {"03", "04"}
    assert all(s["sr"] == 1.0 for s in summary["sequences"].values())
    cal = summary["calibration"]
    assert cal["fit_frames"] == 8 and cal["frames"] == 8 and "first half" in cal["protocol"]
    frames = json.loads((out / "frames.json").read_text())
    assert [f["calibration_split"] for f in frames["03"]] == ["fit"] * 4 + ["report"] * 4
    assert all(0.0 <= f["confidence"] <= 1.0 for f in frames["04"])
    for name in (
        "summary.json",
        "error_cdf.png",
        "trajectory_03.png",
        "trajectory_04.png",
        "reliability.png",
    ):
        assert (out / name).stat().st_size > 0, name
    json.loads((out / "summary.json").read_text())  # strict JSON (no NaN)


def test_given_confidence_is_scored_on_all_frames(tmp_path: Path) -> None:
    poses = _write_sequence(tmp_path / "03")
    seqs = [open_sequence(tmp_path / "03")]
    summary = run_evaluation(
        GroundTruthPredictor(poses), seqs, tmp_path / "e", confidence=Confidence(), progress=False
    )
    assert summary["calibration"]["frames"] == 8 and summary["calibration"]["fit_frames"] == 0


def test_cli_eval(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import typer

    from soar import cli_eval

    poses = _write_sequence(tmp_path / "03")
    runner = CliRunner()
    app = typer.Typer()
    cli_eval.register(app)

    @app.command()
    def other() -> None:  # a second command keeps typer in multi-command mode, as in the real app
        """Placeholder."""

    res = runner.invoke(app, ["eval", "--data", str(tmp_path), "--seqs", "03", "--out", str(tmp_path / "o")])
    assert res.exit_code != 0 and "--map" in res.output
    predictor = GroundTruthPredictor(poses)
    # What the CLI reads of a map: its typed config's confidence models (soar.mapconfig).
    predictor.config = SimpleNamespace(confidence4=Confidence(), confidence6=Confidence())  # type: ignore[attr-defined]
    predictor.manifest = {"confidence_6dof": None}  # type: ignore[attr-defined]
    monkeypatch.setattr(cli_eval, "_load_map", lambda m: predictor)
    args = ["eval", "--data", str(tmp_path), "--seqs", "03", "--out", str(tmp_path / "o"), "--map", "m"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "SR 5m" in res.output and (tmp_path / "o" / "summary.json").is_file()
    res = runner.invoke(app, [*args, "--gravity", "magic"])
    assert res.exit_code != 0 and "--gravity" in res.output
    res = runner.invoke(app, ["eval", "--data", str(tmp_path), "--seqs", "09", "--out", "o", "--map", "m"])
    assert res.exit_code != 0
