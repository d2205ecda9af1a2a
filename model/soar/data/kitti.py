"""KITTI odometry reader: `sequences/XX/velodyne/*.bin` with camera poses and calib.

KITTI poses are left-camera poses relative to the first camera frame; the velodyne poses are
`T_velo = Tr^-1 @ P_cam @ Tr` with `Tr` (velodyne -> camera) from `calib.txt`. Poses are
looked up in `XX/poses.txt` or the dataset's `poses/XX.txt`; times in `XX/times.txt`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from soar.data.base import DatasetError, Sequence
from soar.data.native import parse_poses
from soar_client.pointfiles import PointFileError, read_points


def is_kitti(path: Path) -> bool:
    return (path / "velodyne").is_dir()


def read_calib_tr(path: Path) -> np.ndarray:
    """The 4x4 velodyne -> camera transform `Tr` from a KITTI calib.txt."""
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            try:
                m = np.array(values.split(), dtype=np.float64)
            except ValueError as exc:
                raise DatasetError(f"{path}: bad Tr line ({exc})") from exc
            if m.size != 12:
                raise DatasetError(f"{path}: Tr needs 12 values, has {m.size}")
            tr = np.eye(4)
            tr[:3, :4] = m.reshape(3, 4)
            return tr
    raise DatasetError(f"{path}: no 'Tr:' line")


class KittiSequence(Sequence):
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.name = self.path.name
        self._files = sorted((self.path / "velodyne").glob("*.bin"))
        candidates = [self.path / "poses.txt", self.path.parent.parent / "poses" / f"{self.name}.txt"]
        pose_file = next((c for c in candidates if c.is_file()), None)
        if pose_file is None:
            raise DatasetError(f"{self.path}: no poses (looked for {', '.join(str(c) for c in candidates)})")
        _, cam = parse_poses(pose_file.read_text(), str(pose_file))
        if len(cam) != len(self._files):
            raise DatasetError(
                f"{self.path}: {len(self._files)} scans but {len(cam)} poses in {pose_file.name}"
            )
        calib = self.path / "calib.txt"
        tr = read_calib_tr(calib) if calib.is_file() else np.eye(4)  # without calib: poses are LiDAR poses
        self.poses = np.linalg.inv(tr) @ cam @ tr
        times = self.path / "times.txt"
        if times.is_file():
            self.timestamps = np.loadtxt(times, dtype=np.float64, ndmin=1)
            if len(self.timestamps) != len(self.poses):
                raise DatasetError(f"{times}: {len(self.timestamps)} times for {len(self.poses)} poses")
        else:
            self.timestamps = np.arange(len(self.poses)) * 0.1  # KITTI's Velodyne spins at 10 Hz
        self.sensor = {"format": "kitti", "calib": calib.is_file()}

    def load_points(self, i: int) -> np.ndarray:
        try:
            return read_points(self._files[i], "bin", drop_invalid=False)
        except PointFileError as exc:
            raise DatasetError(str(exc)) from exc
