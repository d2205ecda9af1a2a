"""Sequences of LiDAR frames with ground-truth poses, whatever their on-disk format.

`open_sequence(path)` detects the native layout (docs/data.md), KITTI odometry
(`sequences/XX` with `velodyne/*.bin`) or a folder of PLY/PCD scans with a TUM-style pose
file, and returns a `Sequence`. Poses are (4, 4) float64 sensor -> world throughout.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class DatasetError(ValueError):
    """A data set on disk is missing files or is malformed."""


@dataclass
class Frame:
    points: np.ndarray  # (N, 3) float32, sensor frame
    pose: np.ndarray  # (4, 4) float64, sensor -> world
    timestamp: float
    index: int
    # The IMU's gravity direction (unit, pointing down, sensor frame) and its 1-sigma in
    # degrees, where the data set records an attitude; None where it does not.
    gravity: np.ndarray | None = None
    gravity_sigma_deg: float = 1.0


class Sequence:
    """Base: subclasses fill `name`, `poses`, `timestamps`, `sensor` and implement `load_points`.

    `gravity` (F, 3) is the IMU's gravity direction per frame where the data set has one.
    """

    name: str
    poses: np.ndarray
    timestamps: np.ndarray
    sensor: dict
    gravity: np.ndarray | None = None
    gravity_sigma_deg: float = 1.0

    def __len__(self) -> int:
        return len(self.poses)

    def load_points(self, i: int) -> np.ndarray:
        raise NotImplementedError

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        i %= len(self)
        g = None if self.gravity is None else self.gravity[i]
        return Frame(
            self.load_points(i), self.poses[i], float(self.timestamps[i]), i, g, self.gravity_sigma_deg
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {len(self)} frames)"


def open_sequence(path: str | Path) -> Sequence:
    """Open a sequence folder in any supported layout (auto-detected)."""
    from soar.data import folder, kitti, native

    p = Path(path)
    if not p.is_dir():
        raise DatasetError(f"{p} is not a directory")
    if native.is_native(p):
        return native.NativeSequence(p)
    if kitti.is_kitti(p):
        return kitti.KittiSequence(p)
    if folder.is_scan_folder(p):
        return folder.FolderSequence(p)
    raise DatasetError(
        f"{p}: not a native sequence (poses.txt + scans/), KITTI odometry (velodyne/*.bin) "
        "or a folder of .pcd/.ply scans with a pose file"
    )


@dataclass
class SceneData:
    path: Path
    meta: dict
    sequences: dict[str, Sequence]

    @property
    def mesh_path(self) -> Path:
        return self.path / "mesh.ply"

    def split(self, names: list[str]) -> list[Sequence]:
        missing = [n for n in names if n not in self.sequences]
        if missing:
            raise DatasetError(f"{self.path}: no sequences {missing} (has {sorted(self.sequences)})")
        return [self.sequences[n] for n in names]


def open_scene(path: str | Path) -> SceneData:
    """A scene folder: `scene.json` (optional for foreign data) plus one folder per sequence."""
    p = Path(path)
    if not p.is_dir():
        raise DatasetError(f"{p} is not a directory")
    meta: dict = {}
    if (p / "scene.json").exists():
        try:
            meta = json.loads((p / "scene.json").read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{p / 'scene.json'}: {exc}") from exc
    seqs = {}
    for child in sorted(p.iterdir()):
        if child.is_dir():
            try:
                seqs[child.name] = open_sequence(child)
            except DatasetError:
                continue
    if not seqs:
        raise DatasetError(f"{p}: no sequences found")
    return SceneData(p, meta, seqs)
