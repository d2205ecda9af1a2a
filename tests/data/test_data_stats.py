"""Statistics on cases built so that overlap, offsets and curvature are known."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from soar.data.native import SequenceWriter
from soar.data.sequence import open_sequence
from soar.data.statistics import compare, curvature, overlap_ratio, run_stats, voxel_keys, wrap_deg


def _pose(x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
    a = np.radians(yaw_deg)
    p = np.eye(4)
    p[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    p[:3, 3] = [x, y, z]
    return p


def _write(path: Path, frames: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """frames: (world points, pose); points are stored in the sensor frame as the layout demands."""
    with SequenceWriter(path, {}) as w:
        for i, (world, pose) in enumerate(frames):
            local = (world - pose[:3, 3]) @ pose[:3, :3]
            w.add(local.astype(np.float32), pose, float(i))


def _voxel_centres(ix: np.ndarray, iy: np.ndarray, iz: float = 3) -> np.ndarray:
    gx, gy = np.meshgrid(ix, iy)
    return np.column_stack([gx.ravel() + 0.5, gy.ravel() + 0.5, np.full(gx.size, iz + 0.5)])


def test_voxel_overlap_primitives() -> None:
    a = voxel_keys(np.array([[0.1, 0.1, 0.1], [0.9, 0.2, 0.3], [1.5, 0, 0], [-0.5, 0, 0]]))
    assert len(a) == 3  # the first two share a voxel
    b = voxel_keys(np.array([[0.5, 0.5, 0.5], [5, 5, 5]]))
    assert overlap_ratio(a, b) == pytest.approx(1 / 3)
    assert overlap_ratio(b, a) == pytest.approx(1 / 2)
    assert overlap_ratio(np.zeros(0, np.int64), b) == 0.0
    np.testing.assert_allclose(wrap_deg(np.array([190.0, -190.0, 30.0])), [-170.0, 170.0, 30.0])


def test_curvature_of_a_circle_and_a_line() -> None:
    t = np.linspace(0, np.pi, 40)
    circle = 25.0 * np.column_stack([np.cos(t), np.sin(t)])
    np.testing.assert_allclose(curvature(circle), 1 / 25.0, rtol=1e-3)
    line = np.column_stack([np.arange(10.0), 2 * np.arange(10.0)])
    np.testing.assert_allclose(curvature(line), 0, atol=1e-12)
    hover = np.zeros((5, 2))
    assert np.isnan(curvature(hover)).all()


def test_compare_known_overlap_offsets_and_yaw(tmp_path: Path) -> None:
    # Training frame A at (0, 0) sees voxels x 0..9, y 0..9; training frame B at (100, 0) elsewhere.
    # The test frame sits 3 m from A and sees x 5..14, y 0..9: half its voxels are in A.
    train_a = (_voxel_centres(np.arange(10), np.arange(10)), _pose(0, 0, 60, 30.0))
    train_b = (_voxel_centres(np.arange(100, 110), np.arange(10)), _pose(100, 0, 60, 0.0))
    test = (_voxel_centres(np.arange(5, 15), np.arange(10)), _pose(3, 0, 60, -170.0))
    _write(tmp_path / "01", [train_a, train_b])
    _write(tmp_path / "03", [test])
    r = compare(open_sequence(tmp_path / "03"), [open_sequence(tmp_path / "01")], revisit_radius=2.0)
    assert r["overlap"][0] == pytest.approx(0.5)
    assert r["position_offset_m"][0] == pytest.approx(3.0)
    assert r["yaw_offset_deg"][0] == pytest.approx(160.0)  # -170 - 30 = -200, wrapped
    assert not r["revisit"][0]


def test_run_stats_writes_json_and_plots(tmp_path: Path) -> None:
    scene = tmp_path / "bench" / "tiny"
    rng = np.random.default_rng(0)
    ground = rng.uniform(-40, 40, (400, 2))
    world = np.column_stack([ground, np.zeros(len(ground))])

    def frames(xs, yaw):
        return [(world, _pose(x, 0.5 * x, 50, yaw + 40 * i)) for i, x in enumerate(xs)]

    for name, xs, yaw in (("01", [-10, 0, 10], 0.0), ("02", [-5, 5, 15], 90.0), ("03", [1, 6, 11], 180.0)):
        _write(scene / name, frames(xs, yaw))
    (scene / "04").mkdir()
    _write(scene / "04", frames([20, 30, 40], -90.0))
    (scene / "scene.json").write_text(
        json.dumps({"sequences": {"train": ["01", "02"], "test": ["03", "04"]}})
    )
    res = run_stats(tmp_path / "bench", [], tmp_path / "out", revisit_radius=2.0)
    # Every frame sees the same ground points, so each overlap is exactly 1.
    assert res["scenes"]["tiny"]["03"]["overlap_median"] == pytest.approx(1.0)
    assert res["scenes"]["tiny"]["03"]["revisit_rate"] == pytest.approx(1.0)
    assert res["scenes"]["tiny"]["04"]["revisit_rate"] == pytest.approx(0.0)
    for f in ("stats.json", "trajectories.png", "histograms.png"):
        assert (tmp_path / "out" / f).stat().st_size > 1000
