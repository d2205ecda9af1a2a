"""Sensor recordings as sequences: an Ouster pcap/OSF, or a ROS bag (``.bag``, ``.db3``, ``.mcap``
or a ROS 2 bag folder with ``metadata.yaml``).

The readers live in the client (``soar_client.ouster``, ``soar_client.rosbag``: optional
extras, imported only here and only when such a file is opened); this module gives them
the ``Sequence`` shape the data tools use (``soar data stats``, ``soar eval``), and
``read_frame`` the one frame ``soar localize`` needs.

Ground truth: an Ouster recording's poses come from ``<stem>_poses_kitti.txt`` beside it
(KITTI rows of 12 values, LiDAR -> world, one per frame, as ouster-sdk's own samples ship
them); a bag's from its odometry or pose topic, times the LiDAR -> body extrinsic from
``/tf_static``. Gravity comes from each recording's IMU where it has one.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soar.data.base import DatasetError, Sequence
from soar.data.native import parse_poses

OUSTER_SUFFIXES = (".pcap", ".osf", ".pcapng")  # a pcapng: a vendor's (Wireshark saves them)
BAG_SUFFIXES = (".mcap", ".bag", ".db3")  # and ROS 2 bag folders
SUFFIXES = OUSTER_SUFFIXES + BAG_SUFFIXES
# The cloud topic of bags with several (`soar data stats --topic`), for the bags opened within.
BAG_TOPIC: ContextVar[str | None] = ContextVar("bag_topic", default=None)
# Its odometry or pose topic (`soar map build --pose-topic`): a bag of several must name one.
BAG_POSE_TOPIC: ContextVar[str | None] = ContextVar("bag_pose_topic", default=None)


def is_recording(path: Path) -> bool:
    return (path.is_file() and path.suffix.lower() in SUFFIXES) or (path / "metadata.yaml").is_file()


@dataclass(frozen=True)
class RecordedFrame:
    """One frame of a recording, whatever its kind."""

    points: np.ndarray  # (N, 3) float32, sensor frame
    times: np.ndarray | None  # (N,) seconds within the sweep
    timestamp: float
    gravity: np.ndarray | None  # unit, down, sensor frame
    organized: np.ndarray | None = None  # (beams, columns, 3) for an Ouster frame
    ranges: np.ndarray | None = None  # (beams, columns) metres for an Ouster frame
    sensor: Any = None  # soar_client.sensor_image.SensorIntrinsics for an Ouster frame


@contextmanager
def _reading() -> Iterator[None]:
    """The client readers' RecordingError (each has its own) as the data tools' DatasetError."""
    from soar_client.ouster import RecordingError as OusterError
    from soar_client.rosbag import RecordingError as BagError
    from soar_client.udp_pcap import RecordingError as PcapError  # Velodyne, Hesai, RoboSense, Livox

    try:
        yield
    except (OusterError, BagError, PcapError) as exc:
        raise DatasetError(str(exc)) from exc


def read_frame(path: str | Path, index: int = 0, topic: str | None = None) -> RecordedFrame:
    """Frame ``index`` of a recording (no ground truth needed); ``topic``: a bag's cloud topic."""
    p = Path(path)
    if not is_recording(p):
        raise DatasetError(f"{p}: not a recording ({', '.join(SUFFIXES)})")
    from soar_client.ouster import OusterRecording
    from soar_client.rosbag import BagRecording
    from soar_client.udp_pcap import vendor_reader

    with _reading():
        if (vendor := vendor_reader(p)) is not None:
            reader = vendor(p)
            for i, (stamp, scan) in enumerate(reader.frames()):
                if i == index:
                    return RecordedFrame(scan.points, scan.times, stamp, reader.gravity_at(stamp))
            raise DatasetError(f"{p}: no frame {index}")
        if p.suffix.lower() not in OUSTER_SUFFIXES:
            b = BagRecording(p, cloud_topic=topic or BAG_TOPIC.get()).frame(index)
            return RecordedFrame(b.scan.points, b.scan.times, b.timestamp, b.gravity)
        f = OusterRecording(p).frame(index)
    return RecordedFrame(
        f.points(), f.point_times(), f.timestamp, f.gravity, f.organized_points(), f.ranges, f.intrinsics
    )


def _no_poses(n: int) -> np.ndarray:
    """The poses of a recording opened for a ``--trajectory`` that will give them: NaN until then."""
    return np.full((n, 4, 4), np.nan)


class OusterSequence(Sequence):
    """An Ouster pcap/OSF with ``<stem>_poses_kitti.txt`` beside it (or a trajectory to come)."""

    def __init__(self, path: str | Path, need_poses: bool = True) -> None:
        self.path = Path(path)
        self.name = self.path.stem
        from soar_client.ouster import OusterRecording

        with _reading():
            self.recording = OusterRecording(self.path)
        pose_file = self.path.with_name(self.path.stem + "_poses_kitti.txt")
        has_file = pose_file.is_file()
        if not has_file and need_poses:
            raise DatasetError(
                f"{self.path}: no ground-truth poses ({pose_file.name} beside it, or --trajectory FILE)"
            )
        stamps, grav, self.indices = [], [], []
        for f in self._frames_from(0):
            stamps.append(f.timestamp)
            grav.append(f.gravity)
            self.indices.append(f.index)  # its place in the recording: a dropped frame keeps its pose row
        frames = len(stamps) + self.recording.dropped
        table = parse_poses(pose_file.read_text(), str(pose_file))[1] if has_file else _no_poses(frames)
        if frames != len(table):
            raise DatasetError(f"{self.path}: {frames} frames but {len(table)} poses in {pose_file.name}")
        self.poses = table[self.indices]
        self.timestamps = np.array(stamps)
        self.gravity = np.stack(grav) if grav and all(g is not None for g in grav) else None
        intr = self.recording.intrinsics
        self.sensor = {"format": "ouster", "beams": intr.beams, "columns": intr.columns}
        self._cursor: Any = None
        self._next = 0

    def _frames_from(self, start: int) -> Any:
        with _reading():
            yield from (f for f in self.recording.frames() if f.index >= start)

    def load_points(self, i: int) -> np.ndarray:
        # A pcap has no index to seek by: frames are decoded in order, restarting only when
        # asked for one already passed (a sequential pass decodes each frame once).
        at = self.indices[i]
        if self._cursor is None or at < self._next:
            self._cursor, self._next = self._frames_from(at), at
        for f in self._cursor:
            self._next = f.index + 1
            if f.index == at:
                return f.points()
        raise DatasetError(f"{self.path}: no frame {i}")


class BagSequence(Sequence):
    """A ROS bag with an odometry or pose topic (or a trajectory to come)."""

    def __init__(self, path: str | Path, topic: str | None = None, need_poses: bool = True) -> None:
        self.path = Path(path)
        self.name = self.path.stem
        from soar_client.rosbag import BagRecording

        with _reading():
            self.bag = BagRecording(
                self.path, cloud_topic=topic or BAG_TOPIC.get(), pose_topic=BAG_POSE_TOPIC.get()
            )
        if need_poses and BAG_POSE_TOPIC.get() is None and len(self.bag.pose_topics) > 1:
            topics = ", ".join(self.bag.pose_topics)
            raise DatasetError(
                f"{self.path}: pose topics {topics}; name one (--pose-topic of soar map build)"
            )
        poses = self.bag.poses()
        if poses is None and need_poses:
            raise DatasetError(
                f"{self.path}: no ground-truth poses (no nav_msgs/Odometry or PoseStamped topic; "
                "or --trajectory FILE)"
            )
        self.timestamps = self.bag.timestamps
        self.poses = _no_poses(len(self.timestamps)) if poses is None else poses
        grav = [self.bag.gravity_at(float(s)) for s in self.timestamps]
        self.gravity = np.stack(grav) if grav and all(g is not None for g in grav) else None
        self.sensor = {"format": "rosbag", "topic": self.bag.cloud_topic, "frame": self.bag.lidar_frame}

    def load_points(self, i: int) -> np.ndarray:
        with _reading():
            return self.bag.frame(i).scan.points


class PcapSequence(Sequence):
    """A Velodyne, Hesai, RoboSense or Livox pcap: each rotation (Livox: each 0.1 s) a frame, its
    poses from a ``--trajectory`` (a pcap has none)."""

    def __init__(self, path: str | Path, reader: Any) -> None:
        self.path, self.name = Path(path), Path(path).stem
        with _reading():
            self.recording = reader(self.path)
            self.timestamps = np.array([stamp for stamp, _ in self.recording.frames()])
        self.poses = _no_poses(len(self.timestamps))
        grav = [self.recording.gravity_at(float(s)) for s in self.timestamps]  # Livox's IMU packets
        self.gravity = np.stack(grav) if grav and all(g is not None for g in grav) else None
        self.sensor = {"format": reader.__name__.removesuffix("Recording").lower()}
        self._cursor: Any = None
        self._next = 0

    def load_points(self, i: int) -> np.ndarray:
        # As OusterSequence's: decoded in order, restarting only for a frame already passed.
        if self._cursor is None or i < self._next:
            self._cursor, self._next = enumerate(self.recording.frames()), 0
        with _reading():
            for k, (_, scan) in self._cursor:
                self._next = k + 1
                if k == i:
                    return scan.points
        raise DatasetError(f"{self.path}: no frame {i}")


def open_recording(path: str | Path, need_poses: bool = True) -> Sequence:
    """A recording as a sequence; ``need_poses=False`` when a ``--trajectory`` will give them."""
    from soar_client.udp_pcap import vendor_reader

    p = Path(path)
    if (vendor := vendor_reader(p)) is not None:
        if need_poses:
            kind = vendor.__name__.removesuffix("Recording")
            raise DatasetError(f"{p}: a {kind} pcap has no poses: give them with --trajectory FILE")
        return PcapSequence(p, vendor)
    if p.suffix.lower() in OUSTER_SUFFIXES:
        return OusterSequence(p, need_poses)
    if is_recording(p):
        return BagSequence(p, need_poses=need_poses)
    raise DatasetError(f"{p}: not a recording ({', '.join(SUFFIXES)})")
