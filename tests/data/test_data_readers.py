"""Round trips of the sequence readers: native layout, KITTI odometry, PLY/PCD folder with TUM poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from soar.data.folder import match_nearest, read_tum, stamp_from_name
from soar.data.native import SequenceWriter
from soar.data.sequence import DatasetError, open_scene, open_sequence
from soar_client.pointfiles import write_pcd, write_ply


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        poses[i, :3, :3] = q * np.sign(np.linalg.det(q))
        poses[i, :3, 3] = rng.normal(size=3) * 100 + [4.5e5, 5.7e6, 60]  # UTM-like: needs float64
    return poses


def _clouds(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    return [(rng.normal(size=(50 + 10 * i, 3)) * 20).astype(np.float32) for i in range(n)]


def test_native_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    poses, clouds = _random_poses(rng, 4), _clouds(rng, 4)
    with SequenceWriter(tmp_path / "scene" / "01", {"preset": "test"}) as w:
        for i, (pts, pose) in enumerate(zip(clouds, poses, strict=True)):
            w.add(pts, pose, 0.5 * i)
    seq = open_sequence(tmp_path / "scene" / "01")
    assert len(seq) == 4 and seq.sensor == {"preset": "test"} and seq.name == "01"
    assert seq.poses.dtype == np.float64
    np.testing.assert_allclose(seq.poses, poses, atol=1e-9)  # %.9f keeps UTM-sized values
    np.testing.assert_allclose(seq.timestamps, [0, 0.5, 1.0, 1.5])
    for i in range(4):
        f = seq[i]
        np.testing.assert_array_equal(f.points, clouds[i])
        assert f.index == i and f.timestamp == 0.5 * i
    scene = open_scene(tmp_path / "scene")
    assert list(scene.sequences) == ["01"]


def test_native_errors(tmp_path: Path) -> None:
    with SequenceWriter(tmp_path / "01", {}) as w:
        w.add(np.zeros((2, 3), np.float32), np.eye(4), 0.0)
    (tmp_path / "01" / "scans" / "000001.bin").write_bytes(b"\0" * 12)
    with pytest.raises(DatasetError, match="2 scans but 1 poses"):
        open_sequence(tmp_path / "01")
    with pytest.raises(DatasetError, match="not a directory"):
        open_sequence(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a native sequence"):
        open_sequence(tmp_path / "empty")


def test_kitti_with_calib(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    velo_poses, clouds = _random_poses(rng, 3), _clouds(rng, 3)
    velo_poses[:, :3, 3] -= velo_poses[0, :3, 3]
    tr = _random_poses(rng, 1)[0]
    tr[:3, 3] = [0.27, -0.08, -0.01]
    cam_poses = tr @ velo_poses @ np.linalg.inv(tr)  # what KITTI stores for these velodyne poses
    root = tmp_path / "dataset"
    seq_dir = root / "sequences" / "07"
    (seq_dir / "velodyne").mkdir(parents=True)
    for i, pts in enumerate(clouds):
        xyzi = np.column_stack([pts, rng.random(len(pts)).astype(np.float32)])
        (seq_dir / "velodyne" / f"{i:06d}.bin").write_bytes(xyzi.astype("<f4").tobytes())
    (root / "poses").mkdir()
    np.savetxt(root / "poses" / "07.txt", cam_poses[:, :3, :4].reshape(3, 12), fmt="%.12e")
    (seq_dir / "calib.txt").write_text(
        "P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(f"{v:.12e}" for v in tr[:3, :4].ravel()) + "\n"
    )
    np.savetxt(seq_dir / "times.txt", [0.0, 0.1, 0.2])
    seq = open_sequence(seq_dir)
    assert len(seq) == 3 and seq.sensor["format"] == "kitti"
    np.testing.assert_allclose(seq.poses, velo_poses, atol=1e-6)
    np.testing.assert_allclose(seq.timestamps, [0, 0.1, 0.2])
    np.testing.assert_array_equal(seq[2].points, clouds[2])


@pytest.mark.parametrize("suffix", ["pcd", "ply"])
def test_scan_folder_with_tum_poses(tmp_path: Path, suffix: str) -> None:
    rng = np.random.default_rng(2)
    poses, clouds = _random_poses(rng, 4), _clouds(rng, 4)
    scan_t = 1.7e9 + np.array([0.0, 0.1, 0.2, 5.0])  # the last scan has no pose nearby
    for t, pts in zip(scan_t, clouds, strict=True):
        name = tmp_path / f"{round(t * 1e9)}.{suffix}"  # nanosecond file names
        (write_pcd if suffix == "pcd" else write_ply)(name, pts, binary=suffix == "pcd")
    # The pose file is denser than the scans and slightly offset in time; scans pick the nearest.
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    from scipy.spatial.transform import Rotation

    for k in range(3):
        for dt, pose in ((-0.03, np.eye(4)), (0.01, poses[k])):
            q = Rotation.from_matrix(pose[:3, :3]).as_quat()  # x, y, z, w
            lines.append(" ".join(f"{v:.9f}" for v in [scan_t[k] + dt, *pose[:3, 3], *q]))
    (tmp_path / "poses.txt").write_text("\n".join(lines) + "\n")
    seq = open_sequence(tmp_path)
    assert len(seq) == 3 and seq.skipped == 1
    np.testing.assert_allclose(seq.poses, poses[:3], atol=1e-7)
    np.testing.assert_allclose(seq.timestamps, scan_t[:3])
    np.testing.assert_allclose(seq[1].points, clouds[1], atol=1e-5)
    assert seq.gravity is None and seq[0].gravity is None
    # An imu.txt gives each scan the gravity nearest in time (normalised), and its sigma.
    rows = [f"{scan_t[k] + 0.02:.9f} 0.1 {k} -2 0.25" for k in range(4)]
    (tmp_path / "imu.txt").write_text("\n".join(rows) + "\n")
    seq = open_sequence(tmp_path)
    for k in range(3):
        want = np.array([0.1, k, -2.0]) / np.linalg.norm([0.1, k, -2.0])
        np.testing.assert_allclose(seq[k].gravity, want)
    assert seq[0].gravity_sigma_deg == pytest.approx(0.25)
    (tmp_path / "imu.txt").write_text("0 0 0 -1\n")  # nothing near the scans' times
    with pytest.raises(DatasetError, match="IMU"):
        open_sequence(tmp_path)


def test_native_sequence_reads_imu_gravity(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    poses, clouds = _random_poses(rng, 3), _clouds(rng, 3)
    with SequenceWriter(tmp_path / "s", {"preset": "test"}) as w:
        for k in range(3):
            w.add(clouds[k], poses[k], float(k), (np.array([0.0, 0.0, -2.0]), 0.3))
    seq = open_sequence(tmp_path / "s")
    np.testing.assert_allclose(seq[2].gravity, [0, 0, -1])
    assert seq.gravity_sigma_deg == pytest.approx(0.3)
    (tmp_path / "s" / "imu.txt").write_text("0 0 0 -1 0.3\n")  # one row for three frames
    with pytest.raises(DatasetError, match=r"imu\.txt"):
        open_sequence(tmp_path / "s")


def test_timestamp_helpers(tmp_path: Path) -> None:
    assert stamp_from_name("1700000000123456789.pcd") == pytest.approx(1700000000.123456789)
    assert stamp_from_name("1700000000123.ply") == pytest.approx(1700000000.123)
    assert stamp_from_name("scan_1700000000.250.pcd") == pytest.approx(1700000000.25)
    assert stamp_from_name("frame.pcd") is None
    m = match_nearest(np.array([0.0, 1.04, 3.0]), np.array([1.0, 0.01, 2.0]), tolerance=0.05)
    np.testing.assert_array_equal(m, [1, 0, -1])
    (tmp_path / "poses.txt").write_text(f"5 1 2 3 0 0 {np.sin(0.25)} {np.cos(0.25)}\n")  # qx qy qz qw
    r = read_tum(tmp_path / "poses.txt")[1][0]
    np.testing.assert_allclose(r[:2, :2], [[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]])
