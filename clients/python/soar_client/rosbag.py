"""ROS 2 bags in MCAP: point clouds, IMU, ground-truth poses and the LiDAR's extrinsic.

An optional extra (``pip install 'soar-client[ros]'``: ``mcap`` + ``mcap-ros2-support``, pure
Python), imported only when a bag is opened. What a bag gives:

- frames: each ``sensor_msgs/msg/PointCloud2`` on the cloud topic (the first such topic unless
  named), as points in the cloud's frame with per-point times (``soar_client.pointcloud2``'s
  rules), stamped by its header;
- gravity per frame from ``sensor_msgs/msg/Imu`` (its orientation where it reports one, else
  the mean linear acceleration within 50 ms; a resting IMU's specific force points up),
  rotated into the LiDAR frame;
- the LiDAR -> body extrinsic from ``/tf_static`` (the chain from the cloud's frame up to the
  body frame: the odometry's child frame, else ``base_link``, else the tree's root);
- ground-truth LiDAR poses from ``nav_msgs/msg/Odometry`` or ``geometry_msgs/msg/PoseStamped``
  (the body pose nearest in time, times the extrinsic), where the bag has them.

``write_bag`` writes such a bag (the tests' recordings; a way to hand SOAR a recording).
"""

from __future__ import annotations

import bisect
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from soar_client.codec import DecodedScan
from soar_client.codec_bits import CodecError
from soar_client.pointcloud2 import message_cloud

SUFFIXES = (".mcap",)
CLOUD = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
TF = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"


class RecordingError(ValueError):
    """A bag that cannot be opened or read; the message says why."""


def _mcap() -> tuple[Any, Any]:
    try:
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory
    except ImportError as exc:
        raise RecordingError("reading ROS 2 bags needs mcap: pip install 'soar-client[ros]'") from exc
    return make_reader, DecoderFactory


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """A (x, y, z, w) quaternion (normalised here) -> 3 x 3 rotation."""
    q = np.array([x, y, z, w], np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise RecordingError(f"quaternion {q.tolist()} is not a rotation")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """3 x 3 rotation -> (x, y, z, w), w >= 0."""
    m = np.asarray(r, np.float64)
    w = np.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = np.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2
    y = np.sqrt(max(0.0, 1.0 - m[0, 0] + m[1, 1] - m[2, 2])) / 2
    z = np.sqrt(max(0.0, 1.0 - m[0, 0] - m[1, 1] + m[2, 2])) / 2
    x = float(np.copysign(x, m[2, 1] - m[1, 2]))
    y = float(np.copysign(y, m[0, 2] - m[2, 0]))
    z = float(np.copysign(z, m[1, 0] - m[0, 1]))
    return x, y, z, float(w)


def _transform(translation: Any, rotation: Any) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = quaternion_matrix(rotation.x, rotation.y, rotation.z, rotation.w)
    t[:3, 3] = [translation.x, translation.y, translation.z]
    return t


def _stamp(header: Any) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def _cdr_header(data: bytes) -> tuple[float, str]:
    """(stamp s, frame_id) of a ROS 2 message that starts with a std_msgs/Header, read from
    its CDR bytes: the 4-byte encapsulation, sec (int32), nanosec (uint32), frame_id (string)."""
    if len(data) < 16 or data[0] != 0 or data[1] not in (0, 1):
        raise RecordingError("a cloud message is not CDR-encoded")
    order = "<" if data[1] == 1 else ">"
    sec, nanosec, n = struct.unpack_from(order + "iII", data, 4)
    if 16 + n > len(data):
        raise RecordingError("a cloud message's header is truncated")
    frame = bytes(data[16 : 16 + n]).rstrip(b"\0").decode("utf-8", errors="replace")
    return float(sec) + 1e-9 * float(nanosec), frame


@dataclass(frozen=True)
class BagFrame:
    index: int
    timestamp: float  # the cloud's header stamp, seconds
    frame_id: str
    scan: DecodedScan  # points (N, 3) in the LiDAR frame, times within the sweep
    gravity: np.ndarray | None = None  # unit, down, LiDAR frame


@dataclass
class _Index:
    cloud_topic: str
    cloud_times: list[int] = field(default_factory=list)  # log times, ns
    cloud_stamps: list[float] = field(default_factory=list)
    lidar_frame: str = ""


class BagRecording:
    """One LiDAR's frames in a ROS 2 MCAP bag (read lazily: a frame is read when asked for)."""

    def __init__(
        self,
        path: str | Path,
        *,
        cloud_topic: str | None = None,
        imu_topic: str | None = None,
        pose_topic: str | None = None,
        body_frame: str | None = None,
    ) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() not in SUFFIXES or not self.path.is_file():
            raise RecordingError(f"{self.path}: not a ROS 2 bag (.mcap file)")
        self._make_reader, self._decoders = _mcap()
        try:
            with self.path.open("rb") as f:
                summary = self._make_reader(f).get_summary()
        except Exception as exc:  # the mcap reader raises its own kinds on a bad file
            raise RecordingError(f"{self.path}: not a readable MCAP file ({exc})") from exc
        if summary is None:
            raise RecordingError(f"{self.path}: MCAP file without a summary (not finished writing?)")
        schemas = {sid: s.name for sid, s in summary.schemas.items()}
        self.topics = {c.topic: schemas.get(c.schema_id, "") for c in summary.channels.values()}
        found = cloud_topic or self._topic_of(CLOUD, required=True)
        assert found is not None  # required=True raised otherwise
        self.cloud_topic: str = found
        self.imu_topic = imu_topic or self._topic_of(IMU)
        self.pose_topic = pose_topic or self._topic_of(ODOMETRY) or self._topic_of(POSE)
        for name, topic in (("cloud", self.cloud_topic), ("IMU", self.imu_topic), ("pose", self.pose_topic)):
            if topic is not None and topic not in self.topics:
                raise RecordingError(f"{self.path}: no {name} topic {topic!r} (has {sorted(self.topics)})")
        self._index = _Index(self.cloud_topic)
        self._tf: dict[str, tuple[str, np.ndarray]] = {}
        self._imu: list[tuple[float, str, np.ndarray | None, np.ndarray]] = []
        self._poses: list[tuple[float, str, np.ndarray]] = []
        self._read_all_but_clouds()
        self.body_frame = body_frame or self._default_body()
        self.extrinsic = self.transform(self._index.lidar_frame, self.body_frame)  # LiDAR -> body

    # ---- reading ---------------------------------------------------------------------------
    def _topic_of(self, schema: str, required: bool = False) -> str | None:
        found = sorted(t for t, s in self.topics.items() if s == schema)
        if not found and required:
            raise RecordingError(f"{self.path}: no {schema} topic (has {sorted(self.topics)})")
        return found[0] if found else None

    def _messages(
        self, topics: Iterable[str], start: int | None = None, end: int | None = None
    ) -> Iterator[Any]:
        try:
            with self.path.open("rb") as f:
                reader = self._make_reader(f, decoder_factories=[self._decoders()])
                yield from reader.iter_decoded_messages(topics=list(topics), start_time=start, end_time=end)
        except RecordingError:
            raise
        except Exception as exc:
            raise RecordingError(f"{self.path}: cannot decode its messages ({exc})") from exc

    def _read_all_but_clouds(self) -> None:
        # Only the static tree: /tf's moving frames (odom -> base_link) are no extrinsic.
        topics = [t for t, s in self.topics.items() if s == TF and t.endswith("tf_static")]
        topics += [t for t in (self.imu_topic, self.pose_topic) if t]
        self._index_clouds()
        for _, channel, _, msg in self._messages(topics) if topics else ():
            topic = channel.topic
            if self.topics[topic] == TF:
                for tr in msg.transforms:
                    t = tr.transform
                    self._tf[str(tr.child_frame_id)] = (
                        str(tr.header.frame_id),
                        _transform(t.translation, t.rotation),
                    )
            elif topic == self.imu_topic:
                q = msg.orientation
                has_q = (
                    msg.orientation_covariance[0] != -1.0 and abs(q.x) + abs(q.y) + abs(q.z) + abs(q.w) > 0
                )
                rot = quaternion_matrix(q.x, q.y, q.z, q.w) if has_q else None
                acc = msg.linear_acceleration
                self._imu.append(
                    (_stamp(msg.header), str(msg.header.frame_id), rot, np.array([acc.x, acc.y, acc.z]))
                )
            elif topic == self.pose_topic:
                pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
                child = str(getattr(msg, "child_frame_id", "")) or ""
                self._poses.append((_stamp(msg.header), child, _transform(pose.position, pose.orientation)))
        if not self._index.cloud_times:
            raise RecordingError(f"{self.path}: no messages on {self.cloud_topic}")

    def _index_clouds(self) -> None:
        """Each cloud's log time, stamp and frame, from its CDR header alone: the clouds'
        data (megabytes each) is decoded only when a frame is asked for."""
        try:
            with self.path.open("rb") as f:
                for _, _, message in self._make_reader(f).iter_messages(topics=[self.cloud_topic]):
                    stamp, frame = _cdr_header(message.data)
                    self._index.cloud_times.append(int(message.log_time))
                    self._index.cloud_stamps.append(stamp)
                    self._index.lidar_frame = self._index.lidar_frame or frame
        except RecordingError:
            raise
        except Exception as exc:
            raise RecordingError(f"{self.path}: cannot read its {self.cloud_topic} messages ({exc})") from exc

    def _default_body(self) -> str:
        children = {c for _, c, _ in self._poses if c}
        if len(children) == 1:
            return children.pop()
        frames = set(self._tf) | {p for p, _ in self._tf.values()}
        if "base_link" in frames:
            return "base_link"
        if self._index.lidar_frame in self._tf:  # the root of the LiDAR's chain
            frame = self._index.lidar_frame
            while frame in self._tf:
                frame = self._tf[frame][0]
            return frame
        return self._index.lidar_frame

    def transform(self, child: str, parent: str) -> np.ndarray:
        """child -> parent (4 x 4) through ``/tf_static``; identity for a frame to itself."""

        def to_root(frame: str) -> list[tuple[str, np.ndarray]]:
            """(ancestor, frame -> ancestor) for the frame itself and each ancestor."""
            out, acc, seen = [(frame, np.eye(4))], np.eye(4), {frame}
            while frame in self._tf:
                frame, t = self._tf[frame]
                if frame in seen:
                    raise RecordingError(f"{self.path}: /tf_static has a cycle through {frame!r}")
                seen.add(frame)
                acc = t @ acc
                out.append((frame, acc))
            return out

        a, b = to_root(child), dict(to_root(parent))
        for name, t_child in a:
            if name in b:
                return np.linalg.inv(b[name]) @ t_child
        raise RecordingError(f"{self.path}: no /tf_static chain from {child!r} to {parent!r}")

    # ---- frames ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._index.cloud_times)

    @property
    def timestamps(self) -> np.ndarray:
        return np.asarray(self._index.cloud_stamps, np.float64)

    @property
    def lidar_frame(self) -> str:
        return self._index.lidar_frame

    def message(self, index: int) -> Any:
        """Frame ``index``'s PointCloud2 message as decoded (for ``pointcloud2.from_message``:
        forwarding it as it is)."""
        if not -len(self) <= index < len(self):
            raise RecordingError(f"{self.path}: no frame {index} ({len(self)} frames)")
        times = self._index.cloud_times
        t = times[index % len(self)]
        # Frames are messages, not log times: the k-th cloud of its time (ties come in file order).
        k = index % len(self) - bisect.bisect_left(times, t)  # log times come in order
        for i, (_, _, _, msg) in enumerate(self._messages([self.cloud_topic], start=t, end=t + 1)):
            if i == k:
                return msg
        raise RecordingError(f"{self.path}: frame {index} vanished while reading")

    def frame(self, index: int) -> BagFrame:
        msg = self.message(index)  # which checks the index
        index %= len(self)
        try:
            scan = message_cloud(msg)
        except CodecError as exc:
            raise RecordingError(f"{self.path}: frame {index}: {exc}") from exc
        stamp = _stamp(msg.header)
        return BagFrame(index, stamp, str(msg.header.frame_id), scan, self.gravity_at(stamp))

    def frames(self) -> Iterator[BagFrame]:
        for i in range(len(self)):
            yield self.frame(i)

    def gravity_at(self, stamp: float) -> np.ndarray | None:
        """Down (unit) in the LiDAR frame at ``stamp`` from the IMU topic; None without one."""
        if not self._imu:
            return None
        stamps = np.array([s for s, _, _, _ in self._imu])
        near = int(np.argmin(np.abs(stamps - stamp)))
        if abs(stamps[near] - stamp) > 0.5:
            return None
        _, frame, rot, _ = self._imu[near]
        if rot is not None:
            down = rot.T @ np.array([0.0, 0.0, -1.0])  # the world's down in the IMU frame
        else:
            window = np.abs(stamps - stamp) <= 0.05
            acc = np.mean(
                [a for (_, _, _, a), w in zip(self._imu, window, strict=True) if w] or [self._imu[near][3]], 0
            )
            if np.linalg.norm(acc) < 1e-6:
                return None
            down = -acc
        imu_frame = frame or self.body_frame
        to_lidar = self.transform(imu_frame, self._index.lidar_frame)[:3, :3]
        d = to_lidar @ down
        return d / np.linalg.norm(d)

    def poses(self) -> np.ndarray | None:
        """(F, 4, 4) LiDAR -> world at each cloud's stamp (the nearest pose message); None
        when the bag has no pose topic."""
        if not self._poses:
            return None
        stamps = np.array([s for s, _, _ in self._poses])
        out = []
        for s in self._index.cloud_stamps:
            near = int(np.argmin(np.abs(stamps - s)))
            out.append(self._poses[near][2] @ self.extrinsic)
        return np.stack(out)


# ---------------------------------------------------------------- writing

_TIME = "int32 sec\nuint32 nanosec"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id"
_VEC = "float64 x\nfloat64 y\nfloat64 z"
_QUAT = "float64 x\nfloat64 y\nfloat64 z\nfloat64 w"
_SEP = "\n" + "=" * 80 + "\n"
_ZERO = {"x": 0.0, "y": 0.0, "z": 0.0}


def _msgdef(main: str, deps: Sequence[tuple[str, str]]) -> str:
    return main + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


MSGDEFS = {
    CLOUD: _msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\n"
        "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense",
        [
            ("std_msgs/Header", _HEADER),
            ("builtin_interfaces/Time", _TIME),
            ("sensor_msgs/PointField", "string name\nuint32 offset\nuint8 datatype\nuint32 count"),
        ],
    ),
    IMU: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance",
        [
            ("std_msgs/Header", _HEADER),
            ("builtin_interfaces/Time", _TIME),
            ("geometry_msgs/Quaternion", _QUAT),
            ("geometry_msgs/Vector3", _VEC),
        ],
    ),
    TF: _msgdef(
        "geometry_msgs/TransformStamped[] transforms",
        [
            (
                "geometry_msgs/TransformStamped",
                "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform",
            ),
            ("std_msgs/Header", _HEADER),
            ("builtin_interfaces/Time", _TIME),
            (
                "geometry_msgs/Transform",
                "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation",
            ),
            ("geometry_msgs/Vector3", _VEC),
            ("geometry_msgs/Quaternion", _QUAT),
        ],
    ),
    ODOMETRY: _msgdef(
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist",
        [
            ("std_msgs/Header", _HEADER),
            ("builtin_interfaces/Time", _TIME),
            ("geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose pose\nfloat64[36] covariance"),
            ("geometry_msgs/Pose", "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation"),
            ("geometry_msgs/Point", _VEC),
            ("geometry_msgs/Quaternion", _QUAT),
            ("geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist twist\nfloat64[36] covariance"),
            ("geometry_msgs/Twist", "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular"),
            ("geometry_msgs/Vector3", _VEC),
        ],
    ),
}


def _header(stamp: float, frame: str) -> dict:
    sec = int(np.floor(stamp))
    return {
        "stamp": {"sec": sec, "nanosec": round((stamp - sec) * 1e9) % 1_000_000_000},
        "frame_id": frame,
    }


def _pose_dict(t: np.ndarray) -> tuple[dict, dict]:
    x, y, z, w = matrix_quaternion(t[:3, :3])
    return {"x": float(t[0, 3]), "y": float(t[1, 3]), "z": float(t[2, 3])}, {"x": x, "y": y, "z": z, "w": w}


def cloud_message(points: np.ndarray, times: np.ndarray | None, stamp: float, frame: str) -> dict:
    """A PointCloud2 as a message dict: float32 x, y, z [, t uint32 ns as Ouster's driver]."""
    pts = np.asarray(points, np.float32)
    names = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("t", "<u4")] if times is not None else [])
    rec = np.zeros(len(pts), names)
    rec["x"], rec["y"], rec["z"] = pts.T
    if times is not None:
        rec["t"] = np.rint(np.asarray(times, np.float64) * 1e9).astype(np.uint32)
    fields = [
        {"name": n, "offset": 4 * i, "datatype": 7 if n != "t" else 6, "count": 1}
        for i, (n, _) in enumerate(names)
    ]
    return {
        "header": _header(stamp, frame),
        "height": 1,
        "width": len(pts),
        "fields": fields,
        "is_bigendian": False,
        "point_step": rec.dtype.itemsize,
        "row_step": rec.dtype.itemsize * len(pts),
        "data": rec.tobytes(),
        "is_dense": True,
    }


def tf_static_message(stamp: float, body_frame: str, lidar_frame: str, lidar_to_body: np.ndarray) -> dict:
    """The body -> LiDAR extrinsic as a TFMessage dict (what ``/tf_static`` carries)."""
    trans, rot = _pose_dict(lidar_to_body)
    return {"transforms": [{
        "header": _header(stamp, body_frame), "child_frame_id": lidar_frame,
        "transform": {"translation": trans, "rotation": rot},
    }]}  # fmt: skip


def imu_message(stamp: float, down: np.ndarray, frame: str) -> dict:
    """An Imu dict with no orientation and the specific force of a level attitude: 9.81 m/s^2
    against ``down`` (the gravity direction in ``frame``)."""
    acc = -np.asarray(down, np.float64) / np.linalg.norm(down) * 9.81
    return {
        "header": _header(stamp, frame),
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0},
        "orientation_covariance": [-1.0] + [0.0] * 8,  # no orientation: use the acceleration
        "angular_velocity": _ZERO,
        "angular_velocity_covariance": [0.0] * 9,
        "linear_acceleration": {"x": acc[0], "y": acc[1], "z": acc[2]},
        "linear_acceleration_covariance": [0.0] * 9,
    }


def odometry_message(stamp: float, body_frame: str, body_pose: np.ndarray) -> dict:
    """An Odometry dict: the body's pose in ``map``, no twist."""
    position, orientation = _pose_dict(np.asarray(body_pose, np.float64))
    return {
        "header": _header(stamp, "map"),
        "child_frame_id": body_frame,
        "pose": {"pose": {"position": position, "orientation": orientation}, "covariance": [0.0] * 36},
        "twist": {"twist": {"linear": _ZERO, "angular": _ZERO}, "covariance": [0.0] * 36},
    }


def write_bag(
    path: str | Path,
    clouds: Sequence[tuple[float, np.ndarray, np.ndarray | None]],
    *,
    lidar_frame: str = "lidar",
    body_frame: str = "base_link",
    lidar_to_body: np.ndarray | None = None,
    body_poses: Sequence[np.ndarray] | None = None,
    imu: Sequence[tuple[float, np.ndarray]] | None = None,
    cloud_topic: str = "/points",
) -> Path:
    """Write an MCAP bag: clouds (stamp s, (N, 3) points, times or None) on ``cloud_topic``,
    ``/tf_static`` body -> LiDAR, ``/odom`` body poses per cloud, ``/imu`` (stamp, gravity
    down in the body frame: written as a level attitude's specific force)."""
    try:
        from mcap_ros2.writer import Writer
    except ImportError as exc:
        raise RecordingError(
            "writing ROS 2 bags needs mcap-ros2-support: pip install 'soar-client[ros]'"
        ) from exc
    ext = np.eye(4) if lidar_to_body is None else np.asarray(lidar_to_body, np.float64)
    path = Path(path)
    with path.open("wb") as f:
        w = Writer(f)
        schemas = {name: w.register_msgdef(name, text) for name, text in MSGDEFS.items()}
        t0 = clouds[0][0] if clouds else 0.0
        tf = tf_static_message(t0, body_frame, lidar_frame, ext)
        w.write_message("/tf_static", schemas[TF], tf, log_time=int(t0 * 1e9), publish_time=int(t0 * 1e9))
        for stamp, down in imu or []:
            ns = int(stamp * 1e9)
            w.write_message("/imu", schemas[IMU], imu_message(stamp, down, body_frame), ns, ns)
        for i, (stamp, points, times) in enumerate(clouds):
            ns = int(stamp * 1e9)
            w.write_message(
                cloud_topic, schemas[CLOUD], cloud_message(points, times, stamp, lidar_frame), ns, ns
            )
            if body_poses is not None:
                w.write_message(
                    "/odom", schemas[ODOMETRY], odometry_message(stamp, body_frame, body_poses[i]), ns, ns
                )
        w.finish()
    return path
