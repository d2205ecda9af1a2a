"""The native on-disk layout (docs/data.md): writer and reader.

```
<seq>/sensor.json   sensor preset and mount
<seq>/poses.txt     timestamp_s + 12 values of the 3x4 sensor->world matrix per line
<seq>/scans/NNNNNN.bin   float32 little-endian x, y, z
<seq>/imu.txt       optional: timestamp_s, gravity gx gy gz (unit, down, sensor frame), sigma_deg
<seq>/times/NNNNNN.bin   optional: float32 per-point time (s from the sweep's start), one per point
<seq>/motion.txt    optional: timestamp_s, angular rate wx wy wz (rad/s), velocity vx vy vz (m/s),
                    sensor frame at the sweep's start (what the drone reports with a scan)
```
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from soar.data.base import DatasetError, Sequence


def is_native(path: Path) -> bool:
    return (path / "poses.txt").is_file() and (path / "scans").is_dir()


def format_poses(poses: np.ndarray, timestamps: np.ndarray) -> str:
    """poses.txt text: one line per frame, `%.9f` throughout (exact for byte-level determinism)."""
    rows = np.column_stack([timestamps, np.asarray(poses)[:, :3, :4].reshape(len(poses), 12)])
    return "".join(" ".join(f"{v:.9f}" for v in row) + "\n" for row in rows)


def parse_poses(text: str, source: str) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (F,), poses (F, 4, 4)) from poses.txt text; 12 columns = no timestamps."""
    try:
        rows = [np.array(line.split(), dtype=np.float64) for line in text.splitlines() if line.strip()]
    except ValueError as exc:
        raise DatasetError(f"{source}: non-numeric value ({exc})") from exc
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    widths = {len(r) for r in rows}
    if len(widths) != 1 or widths.pop() not in (12, 13):
        raise DatasetError(f"{source}: every line needs 13 values (timestamp + 3x4) or 12 (3x4)")
    table = np.stack(rows)
    if table.shape[1] == 12:
        stamps, mats = np.arange(len(table), dtype=np.float64), table
    else:
        stamps, mats = table[:, 0], table[:, 1:]
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :4] = mats.reshape(-1, 3, 4)
    if not np.isfinite(poses).all():
        raise DatasetError(f"{source}: non-finite pose values")
    return stamps, poses


def read_motion(path: Path, frames: int) -> np.ndarray | None:
    """(F, 6) sweep motion (wx wy wz vx vy vz) from motion.txt; None if absent."""
    if not path.is_file():
        return None
    try:
        table = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from exc
    if table.shape != (frames, 7) or not np.isfinite(table).all():
        raise DatasetError(f"{path}: expected {frames} rows of 7 finite values, got {table.shape}")
    return table[:, 1:]


def read_imu_frames(path: Path, frames: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(gravity (F, 3) unit vectors, per-frame sigma (F,) degrees) from imu.txt; Nones if absent."""
    if not path.is_file():
        return None, None
    try:
        table = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from exc
    if table.shape != (frames, 5) or not np.isfinite(table).all():
        raise DatasetError(f"{path}: expected {frames} rows of 5 finite values, got {table.shape}")
    g = table[:, 1:4]
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    if (norm < 1e-6).any():
        raise DatasetError(f"{path}: a zero gravity vector")
    return g / norm, table[:, 4].copy()


class SequenceWriter:
    """Writes one native sequence frame by frame."""

    def __init__(self, path: str | Path, sensor: dict):
        self.path = Path(path)
        (self.path / "scans").mkdir(parents=True, exist_ok=True)
        (self.path / "sensor.json").write_text(json.dumps(sensor, indent=2, sort_keys=True) + "\n")
        self._poses: list[np.ndarray] = []
        self._stamps: list[float] = []
        self._gravity: list[tuple[np.ndarray, float]] = []
        self._motion: list[np.ndarray] = []

    def add(
        self,
        points: np.ndarray,
        pose: np.ndarray,
        timestamp: float,
        gravity: tuple[np.ndarray, float] | None = None,
        times: np.ndarray | None = None,
        motion: np.ndarray | None = None,
    ) -> None:
        """One frame; ``gravity`` = (IMU gravity direction in the sensor frame, its 1-sigma in degrees);
        ``times`` = per-point time (s); ``motion`` = the reported sweep motion (wx wy wz vx vy vz)."""
        pts = np.asarray(points, dtype="<f4")
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {pts.shape}")
        name = f"{len(self._poses):06d}.bin"
        (self.path / "scans" / name).write_bytes(pts.tobytes())
        if times is not None:
            t = np.asarray(times, dtype="<f4").reshape(-1)
            if len(t) != len(pts):
                raise ValueError(f"{len(t)} per-point times for {len(pts)} points")
            (self.path / "times").mkdir(exist_ok=True)
            (self.path / "times" / name).write_bytes(t.tobytes())
        if motion is not None:
            self._motion.append(np.asarray(motion, dtype=np.float64).reshape(6))
        self._poses.append(np.asarray(pose, dtype=np.float64))
        self._stamps.append(float(timestamp))
        if gravity is not None:
            self._gravity.append((np.asarray(gravity[0], dtype=np.float64), float(gravity[1])))

    def close(self) -> None:
        text = format_poses(np.array(self._poses).reshape(-1, 4, 4), np.array(self._stamps))
        (self.path / "poses.txt").write_text(text)
        if self._gravity:
            if len(self._gravity) != len(self._poses):
                raise ValueError("gravity must be given for every frame or for none")
            rows = [
                f"{t:.9f} {g[0]:.9f} {g[1]:.9f} {g[2]:.9f} {s:.4f}\n"
                for t, (g, s) in zip(self._stamps, self._gravity, strict=True)
            ]
            (self.path / "imu.txt").write_text("".join(rows))
        if self._motion:
            if len(self._motion) != len(self._poses):
                raise ValueError("sweep motion must be given for every frame or for none")
            rows = [
                f"{t:.9f} " + " ".join(f"{x:.9f}" for x in m) + "\n"
                for t, m in zip(self._stamps, self._motion, strict=True)
            ]
            (self.path / "motion.txt").write_text("".join(rows))

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()


class NativeSequence(Sequence):
    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not is_native(self.path):
            raise DatasetError(f"{self.path}: missing poses.txt or scans/")
        self.name = self.path.name
        self.timestamps, self.poses = parse_poses(
            (self.path / "poses.txt").read_text(), str(self.path / "poses.txt")
        )
        self._files = sorted((self.path / "scans").glob("*.bin"))
        if len(self._files) != len(self.poses):
            raise DatasetError(f"{self.path}: {len(self._files)} scans but {len(self.poses)} poses")
        self.gravity, self.gravity_sigmas = read_imu_frames(self.path / "imu.txt", len(self.poses))
        if self.gravity_sigmas is not None:
            self.gravity_sigma_deg = float(np.median(self.gravity_sigmas))
        self.motion = read_motion(self.path / "motion.txt", len(self.poses))
        self._has_times = (self.path / "times").is_dir()
        sensor_file = self.path / "sensor.json"
        try:
            self.sensor = json.loads(sensor_file.read_text()) if sensor_file.exists() else {}
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{sensor_file}: {exc}") from exc

    def load_points(self, i: int) -> np.ndarray:
        data = self._files[i].read_bytes()
        if len(data) % 12:
            raise DatasetError(
                f"{self._files[i]}: {len(data)} bytes is not a whole number of xyz float32 points"
            )
        return np.frombuffer(data, dtype="<f4").reshape(-1, 3).copy()

    def load_times(self, i: int) -> np.ndarray | None:
        if not self._has_times:
            return None
        path = self.path / "times" / self._files[i].name
        if not path.is_file():
            raise DatasetError(f"{path}: missing (the sequence stores per-point times)")
        return np.frombuffer(path.read_bytes(), dtype="<f4").copy()
