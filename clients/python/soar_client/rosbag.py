"""ROS bags: point clouds, IMU, ground-truth poses and the LiDAR's extrinsic.

The ``ros`` extra (``pip install 'soar-client[ros]'``: ``rosbags`` + ``mcap``, pure Python),
imported only when a bag is opened. rosbags reads ROS 1 ``.bag``, ROS 2 ``.db3``/``.mcap`` files
and bag folders (``metadata.yaml`` + split files); an MCAP it refuses (ROS 1-encoded, or no
summary: the recorder died) is read in file order by the ``mcap`` library up to its last complete
record, decoded with rosbags' types. A length past the file's end is refused before allocating;
any damage is one ``RecordingError``. A bag gives:

- frames: each ``sensor_msgs/msg/PointCloud2`` on the cloud topic (the only one; of several,
  ``cloud_topic=`` names one, else an error lists them): points in the cloud's frame with
  per-point times (``soar_client.pointcloud2``'s rules), stamped by its header;
- gravity per frame from ``sensor_msgs/msg/Imu`` (its orientation where it reports one, else
  the mean linear acceleration within 50 ms: a resting IMU's specific force points up);
- the LiDAR -> body extrinsic from ``/tf_static`` (the chain from the cloud's frame up to the
  body frame: the odometry's child frame, else ``base_link``, else the tree's root);
- ground-truth LiDAR poses from ``nav_msgs/msg/Odometry`` or ``geometry_msgs/msg/PoseStamped``
  (the body pose nearest in time, times the extrinsic);
- an ouster-ros bag's sensor: ``intrinsics`` from its metadata JSON (``std_msgs/msg/String`` on
  ``/ouster/metadata``), and each organized cloud of that sensor's ``ranges`` (its ``range``
  field, mm, once its points are checked on the sensor's rays), what ``sensor-range`` sends;
- an ouster-ros bag of raw packets (``PacketMsg`` on ``/ouster/lidar_packets``, no cloud): its
  sensor's complete scans, decoded by ouster-sdk (the ``ouster`` extra) with that metadata as
  the pcap reader does (``soar_client.ouster``): points in ``os_sensor``, stamped by the sensor's
  clock (ouster-ros' default), their ``ranges``; gravity from ``/ouster/imu_packets`` too.
"""

from __future__ import annotations

import io
import json
import os
import warnings
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from soar_client.codec_bits import CodecError, DecodedScan
from soar_client.pointcloud2 import DATATYPES, message_cloud
from soar_client.sensor_image import SensorIntrinsics

SUFFIXES = (".bag", ".db3", ".mcap")
CLOUD = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
TF = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"
STRING = "std_msgs/msg/String"  # ouster-ros' /ouster/metadata: the sensor's metadata JSON
# Livox's own point message (livox_ros_driver and driver2): points with ns offsets from timebase.
LIVOX = ("livox_ros_driver2/msg/CustomMsg", "livox_ros_driver/msg/CustomMsg")
# velodyne_driver's packets of one rotation (decoded by velodyne-decoder, the ``velodyne`` extra).
VELODYNE = "velodyne_msgs/msg/VelodyneScan"
VELODYNE_MSGS = {VELODYNE: "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets",
                 "velodyne_msgs/msg/VelodynePacket": "time stamp\nuint8[1206] data"}  # fmt: skip
# ouster-ros' raw UDP payloads (``uint8[] buf``; ouster_ros' own before driver 0.10).
PACKETS = ("ouster_sensor_msgs/msg/PacketMsg", "ouster_ros/msg/PacketMsg")
OUSTER_FRAME = "os_sensor"  # ouster-ros' sensor_frame: where the SDK's points lie
_NO_SDK = "reading Ouster packets in a bag needs ouster-sdk: pip install 'soar-client[ouster]'"
# Where a topic is named on the command line (the error for a bag with several clouds says so).
TOPIC_OPTIONS = (
    "--topic of soar-client replay, soar localize, eval, data stats, map build; cloud_topic= in Python"
)


class RecordingError(ValueError):
    """A bag that cannot be opened or read; the message says why."""


class _PastEnd(EOFError):
    """A read past the end of the file: a corrupt length, or the file was cut short."""


def is_bag(path: str | Path) -> bool:
    """A ``.bag``, ``.db3`` or ``.mcap`` file, or a ROS 2 bag folder (``metadata.yaml``)."""
    p = Path(path)
    return (p.is_file() and p.suffix.lower() in SUFFIXES) or (p / "metadata.yaml").is_file()


class _Bounded(io.BufferedReader):
    """A bag file that refuses a read past its end (by more than ``slack``) before allocating."""

    def __init__(self, path: str | Path, slack: int = 0) -> None:
        super().__init__(io.FileIO(path))
        self.size, self.slack = os.fstat(self.fileno()).st_size, slack

    def read(self, n: int | None = -1, /) -> bytes:
        if n is not None and n > self.size - self.tell() + self.slack:
            raise _PastEnd(f"a record claims {n} bytes at byte {self.tell()} of {self.size}")
        return super().read(n)


class _BoundedPath(type(Path())):  # type: ignore[misc]  # the OS's concrete Path class
    """A path whose binary reads are ``_Bounded`` (what rosbags' readers open; a stream's buffer,
    zstd's of a compressed bag folder, may run up to 1 MiB past the end)."""

    def open(self, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        return _Bounded(self, 1 << 20) if mode == "rb" else super().open(mode, *args, **kwargs)


@contextmanager
def _failing(path: Path, what: str) -> Iterator[None]:
    """The libraries' errors (their kinds are many) as one RecordingError naming the bag."""
    try:
        yield
    except RecordingError:
        raise
    except Exception as exc:  # struct.error, AssertionError, MemoryError, _PastEnd, the readers' own
        raise RecordingError(f"{path}: {what} ({type(exc).__name__}: {exc})") from exc


def _open(path: Path) -> _Rosbags | _Mcap:
    if path.suffix.lower() != ".mcap":
        with _failing(path, "not a readable ROS bag"):
            return _Rosbags(path)
    try:
        return _Rosbags(path)
    except Exception as exc:  # ROS 1-encoded, or no summary: the mcap library reads those
        with _failing(path, f"not a readable MCAP file (rosbags: {type(exc).__name__}: {exc}); mcap"):
            return _Mcap(path)


class _Rosbags:
    """A bag through rosbags' AnyReader (``seeks``: ``start=`` skips by the index)."""

    seeks = True

    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        store = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.LATEST)
        store.register({k: v for m, d in VELODYNE_MSGS.items() for k, v in get_types_from_msg(d, m).items()})
        self.reader = lambda: AnyReader([_BoundedPath(path)], default_typestore=store)  # a bag without types
        with self.reader() as r:
            self.topics = {t: (i.msgtype or "", i.msgcount) for t, i in r.topics.items()}

    def messages(self, topics: Iterable[str], start: int | None = None) -> Iterator[tuple[str, int, Any]]:
        (reader := self.reader()).open()
        try:
            conns = [c for c in reader.connections if c.topic in set(topics)]
            for c, t, raw in reader.messages(conns, start=start) if conns else ():
                yield c.topic, t, reader.deserialize(raw, c.msgtype)
        finally:
            with suppress(Exception):  # a cursor closed at exit: rosbags' close() imports
                reader.close()


class _Mcap:
    """An MCAP rosbags refuses, through the mcap library's non-seeking reader (in file order:
    ``seeks`` False, frames are counted from the start) and decoded with rosbags' types."""

    seeks = False

    def __init__(self, path: Path) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path, self.store, self.types = path, get_typestore(Stores.EMPTY), dict[int, str]()
        counts: dict[str, list] = {}
        for schema, channel, _ in self._records(None):
            counts.setdefault(channel.topic, [self._type(schema), 0])[1] += 1
        if not counts:
            raise EOFError("not one whole message in it")
        self.topics = {t: (typ, n) for t, (typ, n) in counts.items()}

    def _type(self, schema: Any) -> str:
        from rosbags.typesys import get_types_from_msg
        from rosbags.typesys.msg import normalize_msgtype

        if schema is not None and schema.id not in self.types:
            self.types[schema.id] = name = normalize_msgtype(schema.name)
            if schema.encoding in ("ros1msg", "ros2msg"):
                self.store.register(get_types_from_msg(schema.data.decode(), name))
        return "" if schema is None else self.types[schema.id]

    def _records(self, topics: list[str] | None) -> Iterator[Any]:
        from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
        from mcap.reader import NonSeekingReader

        with _Bounded(self.path) as f:
            reader = NonSeekingReader(f, record_size_limit=f.size)
            try:
                yield from reader.iter_messages(topics, log_time_order=False)
            except (EndOfFile, RecordLengthLimitExceeded, _PastEnd) as exc:
                if topics is None:  # once, on opening
                    warnings.warn(f"{self.path}: cut short, read up to the cut ({exc})", stacklevel=4)

    def messages(self, topics: Iterable[str], start: int | None = None) -> Iterator[tuple[str, int, Any]]:
        ros1 = {"ros1": self.store.deserialize_ros1}
        for schema, channel, message in self._records(list(topics)):
            decode = ros1.get(channel.message_encoding, self.store.deserialize_cdr)
            yield channel.topic, message.log_time, decode(message.data, self._type(schema))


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


def _transform(translation: Any, rotation: Any) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = quaternion_matrix(rotation.x, rotation.y, rotation.z, rotation.w)
    t[:3, 3] = [translation.x, translation.y, translation.z]
    return t


def _stamp(header: Any) -> float:
    """A header's (or a VelodynePacket's) stamp, seconds."""
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


@dataclass(frozen=True)
class BagFrame:
    index: int
    timestamp: float  # the cloud's header stamp, seconds
    frame_id: str
    scan: DecodedScan  # points (N, 3) in the LiDAR frame, times within the sweep
    gravity: np.ndarray | None = None  # unit, down, LiDAR frame
    shape: tuple[int, int] = (1, 0)  # the cloud's (height, width): (beams, columns) organized
    ranges: np.ndarray | None = None  # (beams, columns) m of the bag's ``intrinsics``, 0: none


class _OusterPackets:
    """ouster-sdk's decoding (its packet format and scan batcher) of a bag's Ouster packets."""

    def __init__(self, path: Path, topic: str | None, metadata: str) -> None:
        try:
            from ouster.sdk import core
        except ImportError as exc:
            raise RecordingError(_NO_SDK) from exc
        from soar_client.ouster import intrinsics_of

        if not metadata:  # without it the packets' layout and the beams' angles are unknown
            raise RecordingError(f"{path}: Ouster packets but no sensor metadata ({STRING} /ouster/metadata)")
        try:  # the frame size is checked (intrinsics_of) before the batcher allocates a frame
            self.core, self.info, self.path = core, core.SensorInfo(metadata), path
            self.intrinsics, self.format = intrinsics_of(self.info), core.PacketFormat(self.info)
        except Exception as exc:  # the SDK's parse errors (RuntimeError, ValueError), a CodecError
            raise RecordingError(f"{path}: {topic} is no usable Ouster metadata ({exc})") from exc

    def _packet(self, msg: Any, kind: Any, size: int) -> Any:
        buf, f = np.asarray(msg.buf, np.uint8), self.info.format
        if len(buf) not in (size, size + 1):  # +1: older ouster-ros bags (as the SDK's bag reader)
            why = f"{f.udp_profile_lidar}, {f.columns_per_packet} x {f.pixels_per_column}: {size} bytes"
            raise RecordingError(f"{self.path}: a {len(buf)}-byte packet; the metadata's ({why}): another's?")
        packet = kind(self.format)
        packet.buf[:] = buf[:size]
        return packet

    def scans(self, messages: Iterable[tuple[str, int, Any]], imu: list) -> Iterator[tuple[int, Any]]:
        """(log time of its first packet, ``LidarFrame``, valid until the next) of each complete
        scan (the batcher keeps one frame: memory bounded by the metadata's); IMU packets'
        accelerometer (in the sensor frame) appended to ``imu`` as ``BagRecording._imu``'s."""
        core, window = self.core, self.info.format.column_window
        rot = np.asarray(self.info.imu_to_sensor_transform, np.float64)[:3, :3]  # IMU -> sensor frame
        batcher, scan, starts = core.FrameBatcher(self.info), core.LidarFrame(self.info), dict[int, int]()
        for topic, t, msg in messages:
            if topic.endswith("imu_packets"):
                p = self._packet(msg, core.ImuPacket, self.format.imu_packet_size)
                imu.append((p.accel_ts() * 1e-9, OUSTER_FRAME, None, rot @ np.ravel(p.accel())[:3]))
                continue
            packet = self._packet(msg, core.LidarPacket, self.format.lidar_packet_size)
            if packet.validate(self.info) != core.PacketValidationFailure.NONE:
                continue  # another sensor's or session's (serial, init id), as the SDK drops them
            starts.setdefault(packet.frame_id(), t)  # frame id -> its first packet's log time
            if batcher.batch(packet, scan):  # ``scan`` is done; the batcher holds the next's first packets
                first = starts.pop(scan.frame_id, t)
                if scan.complete(window):
                    yield first, scan
                while len(starts) > 4:  # a late packet's frame id, never batched again
                    starts.pop(next(iter(starts)))
        if scan.frame_id in starts and scan.complete(window):  # the last scan: no next one ended it
            yield starts[scan.frame_id], scan


def _scan_of(msg: Any) -> DecodedScan:
    """A PointCloud2's points and times, or a Livox CustomMsg's (``offset_time``: ns from the
    message's ``timebase``, the times within its sweep), or a VelodyneScan's (its packets decoded)."""
    if msg.__msgtype__ == VELODYNE:
        from soar_client.velodyne import decode_scan

        return decode_scan([(_stamp(p), bytes(p.data)) for p in msg.packets])
    if msg.__msgtype__ not in LIVOX:
        return message_cloud(msg)
    pts = msg.points
    xyz = np.array([(p.x, p.y, p.z) for p in pts], np.float32).reshape(-1, 3)
    return DecodedScan(xyz, np.array([p.offset_time for p in pts], np.float64).astype(np.float32) * 1e-9)


class BagRecording:
    """One LiDAR's frames in a ROS bag (read lazily: a frame is read when asked for; frames
    asked for in order are read in one pass)."""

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
        if not is_bag(self.path):
            raise RecordingError(f"{self.path}: not a ROS bag ({', '.join(SUFFIXES)} or a bag folder)")
        try:
            import rosbags  # noqa: F401
        except ImportError as exc:
            raise RecordingError("reading ROS bags needs rosbags: pip install 'soar-client[ros]'") from exc
        self._source = _open(self.path)
        self.topics = {t: typ for t, (typ, _) in self._source.topics.items()}
        clouds = {
            t: n for t, (typ, n) in sorted(self._source.topics.items()) if typ in (CLOUD, *LIVOX, VELODYNE)
        }
        if not clouds:  # an ouster-ros bag of raw packets: its lidar packets (not its IMU's)
            clouds = {t: n for t, (typ, n) in sorted(self._source.topics.items())
                      if typ in PACKETS and not t.endswith("imu_packets")}  # fmt: skip
        if cloud_topic is None and len(clouds) != 1:
            if not clouds:
                raise RecordingError(f"{self.path}: no {CLOUD} topic (has {sorted(self.topics)})")
            listed = ", ".join(f"{t} ({n} messages)" for t, n in clouds.items())
            raise RecordingError(f"{self.path}: {CLOUD} topics {listed}; name one ({TOPIC_OPTIONS})")
        self.cloud_topic: str = cloud_topic or next(iter(clouds))
        self.imu_topic = imu_topic or self._topic_of(IMU)
        # the odometry topics, else the pose ones: of several, the first unless one is named
        odometry, poses = ([t for t, s in sorted(self.topics.items()) if s == k] for k in (ODOMETRY, POSE))
        self.pose_topics = odometry or poses
        self.pose_topic = pose_topic or next(iter(self.pose_topics), None)
        strings = (t for t, s in sorted(self.topics.items()) if s == STRING and t.endswith("metadata"))
        self.metadata_topic, self._metadata = next(strings, None), ""
        for name, topic in (("cloud", self.cloud_topic), ("IMU", self.imu_topic), ("pose", self.pose_topic)):
            if topic is not None and topic not in self.topics:
                raise RecordingError(f"{self.path}: no {name} topic {topic!r} (has {sorted(self.topics)})")
        self._times, self._stamps, self._lidar_frame = list[int](), list[float](), ""  # log ns, stamp s
        self._tf: dict[str, tuple[str, np.ndarray]] = {}
        self._imu: list[tuple[float, str, np.ndarray | None, np.ndarray]] = []
        self._poses: list[tuple[float, str, np.ndarray]] = []
        self._cursor: Iterator[Any] | None = None
        self._sensor: _OusterPackets | None = None  # the decoder of a bag of Ouster packets
        self._next = 0
        with _failing(self.path, "a message of an unexpected shape"):
            self._read_all()
        self.body_frame = body_frame or self._default_body()
        self.extrinsic = self.transform(self._lidar_frame, self.body_frame)  # LiDAR -> body
        # the sensor of an ouster-ros bag, else None; of packets, the SDK's (as the pcap reader's)
        self.intrinsics = self._sensor.intrinsics if self._sensor else self._intrinsics()

    # ---- reading ---------------------------------------------------------------------------
    def _topic_of(self, schema: str) -> str | None:
        return next((t for t, s in sorted(self.topics.items()) if s == schema), None)

    def _messages(self, topics: Iterable[str], start: int | None = None) -> Iterator[tuple[str, int, Any]]:
        with _failing(self.path, "cannot decode its messages"):
            yield from self._source.messages(topics, start)

    def _read_all(self) -> None:
        """One pass: each cloud's log time, stamp and frame (its points are decoded only when
        its frame is asked for), the static tree, the IMU and the poses."""
        # Only the static tree: /tf's moving frames (odom -> base_link) are no extrinsic.
        topics = [t for t, s in self.topics.items() if s == TF and t.endswith("tf_static")]
        packets = self.topics[self.cloud_topic] in PACKETS  # decoded once the metadata is read
        topics += [t for t in (None if packets else self.cloud_topic, self.imu_topic, self.pose_topic) if t]
        topics += [self.metadata_topic] if self.metadata_topic else []
        for topic, log_time, msg in self._messages(topics):
            if topic == self.cloud_topic:
                self._times.append(int(log_time))
                self._stamps.append(_stamp(msg.header))
                self._lidar_frame = self._lidar_frame or str(msg.header.frame_id)
            elif self.topics[topic] == TF:
                for tr in msg.transforms:
                    parent, t = str(tr.header.frame_id), tr.transform
                    self._tf[str(tr.child_frame_id)] = (parent, _transform(t.translation, t.rotation))
            elif topic == self.imu_topic:
                q = msg.orientation
                has_q = msg.orientation_covariance[0] != -1.0 and np.abs([q.x, q.y, q.z, q.w]).sum() > 0
                rot = quaternion_matrix(q.x, q.y, q.z, q.w) if has_q else None
                acc = msg.linear_acceleration
                self._imu.append(
                    (_stamp(msg.header), str(msg.header.frame_id), rot, np.array([acc.x, acc.y, acc.z]))
                )
            elif topic == self.pose_topic:
                pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
                child = str(getattr(msg, "child_frame_id", "")) or ""
                self._poses.append((_stamp(msg.header), child, _transform(pose.position, pose.orientation)))
            elif topic == self.metadata_topic:
                self._metadata = self._metadata or str(msg.data)
        if packets:
            self._sensor = _OusterPackets(self.path, self.metadata_topic, self._metadata)
            self._lidar_frame = OUSTER_FRAME
            for first, scan in self._stream(None, imu=self.imu_topic is None):  # no Imu topic: its packets
                self._times.append(first)  # the stamp: the first valid column's (frame_of's)
                self._stamps.append(float(scan.timestamp[scan.get_first_valid_column()]) * 1e-9)
        if not self._times:
            what = "complete scan of the metadata's sensor" if packets else "messages"  # its serial, init id
            raise RecordingError(f"{self.path}: no {what} on {self.cloud_topic}")

    def _stream(self, start: int | None, imu: bool = False) -> Iterator[tuple[int, Any]]:
        """(log time, message) on the cloud topic, or (log time of its first packet, scan) of
        packets; ``imu``: IMU packets read on the way, into ``_imu`` (else none: ``* imu``)."""
        imus = [t for t, s in self.topics.items() if s in PACKETS and t.endswith("imu_packets")] * imu
        msgs = self._messages([self.cloud_topic, *imus], start)
        if self._sensor is None:
            return ((t, msg) for _, t, msg in msgs)
        return self._sensor.scans(msgs, self._imu)

    def _intrinsics(self) -> SensorIntrinsics | None:
        """The metadata's sensor; clouds in its LiDAR frame (ouster-ros' ``point_cloud_frame``
        ``os_lidar``) are its points without the lidar -> sensor transform."""
        try:
            intr = SensorIntrinsics.from_ouster(json.loads(self._metadata)) if self._metadata else None
        except (ValueError, AttributeError) as exc:  # bad JSON, not a dict, not Ouster's (CodecError)
            warnings.warn(f"{self.path}: {self.metadata_topic} is no sensor metadata ({exc})", stacklevel=3)
            return None
        return replace(intr, lidar_to_sensor=None) if intr and self._lidar_frame.endswith("lidar") else intr

    def _ranges(self, msg: Any, index: int) -> np.ndarray | None:
        """An organized cloud of ``intrinsics``' sensor -> its (beams, columns) ranges, metres:
        its ``range`` field (mm), else measured from x, y, z; None for any other cloud."""
        intr, shape, step = self.intrinsics, (int(msg.height), int(msg.width)), int(msg.point_step)
        if intr is None or shape != (intr.beams, intr.columns):
            return None
        f = {str(x.name): x for x in msg.fields}
        names = [n for n in ("x", "y", "z", "range") if n in f]
        kinds, offsets = ["<" + DATATYPES[f[n].datatype] for n in names], [f[n].offset for n in names]
        dt = np.dtype({"names": names, "formats": kinds, "offsets": offsets, "itemsize": step})
        rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(shape[0], -1)[:, : shape[1] * step]
        rec = np.ascontiguousarray(rows).view(dt)
        try:  # the points checked on the sensor's rays: a cloud of another frame or sensor is not
            r = intr.ranges_from_points(np.stack([rec[a] for a in "xyz"], axis=-1))
        except CodecError as exc:
            warnings.warn(f"{self.path}: frame {index} is no image of the sensor ({exc})", stacklevel=4)
            return None
        return np.where(r > 0, rec["range"] / 1000.0, 0.0) if "range" in f else r

    def _default_body(self) -> str:
        children = {c for _, c, _ in self._poses if c}
        if len(children) == 1:
            return children.pop()
        frames = set(self._tf) | {p for p, _ in self._tf.values()}
        if "base_link" in frames:
            return "base_link"
        return self._to_root(self._lidar_frame)[-1][0]  # the root of the LiDAR's chain

    def _to_root(self, frame: str) -> list[tuple[str, np.ndarray]]:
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

    def transform(self, child: str, parent: str) -> np.ndarray:
        """child -> parent (4 x 4) through ``/tf_static``; identity for a frame to itself."""
        a, b = self._to_root(child), dict(self._to_root(parent))
        for name, t_child in a:
            if name in b:
                return np.linalg.inv(b[name]) @ t_child
        raise RecordingError(f"{self.path}: no /tf_static chain from {child!r} to {parent!r}")

    # ---- frames ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._times)

    @property
    def timestamps(self) -> np.ndarray:
        return np.asarray(self._stamps, np.float64)

    @property
    def lidar_frame(self) -> str:
        return self._lidar_frame

    def message(self, index: int) -> Any:
        """Frame ``index``'s PointCloud2 message as decoded (for ``pointcloud2.from_message``:
        forwarding it as it is); of packets, the SDK's ``LidarFrame``, valid until the next read."""
        if not -len(self) <= index < len(self):
            raise RecordingError(f"{self.path}: no frame {index} ({len(self)} frames)")
        index %= len(self)
        if self._cursor is None or index != self._next:
            # Frames are messages, not log times: from the frame's log time on, the clouds
            # before it at that time (or, where the reader cannot seek, all before it) come first.
            t = self._times[index] if self._source.seeks else None
            skip = index if t is None else sum(1 for s in self._times[:index] if s >= t)
            self._cursor = (msg for _, msg in self._stream(t))
            for _ in range(skip):
                next(self._cursor, None)
        msg = next(self._cursor, None)
        if msg is None:
            self._cursor = None
            raise RecordingError(f"{self.path}: frame {index} vanished while reading")
        self._next = index + 1
        return msg

    def frame(self, index: int) -> BagFrame:
        msg = self.message(index)  # which checks the index
        index %= len(self)
        with _failing(self.path, f"frame {index}"):  # a CodecError, or a message of another shape
            if self._sensor is not None:  # a scan of packets: the pcap reader's frame (one return)
                from soar_client.ouster import frame_of

                f = frame_of(self._sensor.info, self._sensor.intrinsics, index, msg)
                scan = DecodedScan(f.points(), f.point_times().astype(np.float32))
                r = f.ranges if f.ranges2 is None else None  # sensor-range carries one return
                stamp = self._stamps[index]
                return BagFrame(index, stamp, OUSTER_FRAME, scan, self.gravity_at(stamp), f.ranges.shape, r)
            scan, stamp, frame = _scan_of(msg), _stamp(msg.header), str(msg.header.frame_id)
            if msg.__msgtype__ in (*LIVOX, VELODYNE):  # a rosette, packets: no image to send as sensor-range
                shape, ranges = (1, len(scan.points)), None
            else:
                shape, ranges = (int(msg.height), int(msg.width)), self._ranges(msg, index)
        return BagFrame(index, stamp, frame, scan, self.gravity_at(stamp), shape, ranges)

    def frames(self) -> Iterator[BagFrame]:
        return (self.frame(i) for i in range(len(self)))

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
        to_lidar = self.transform(imu_frame, self._lidar_frame)[:3, :3]
        d = to_lidar @ down
        return d / np.linalg.norm(d)

    def poses(self) -> np.ndarray | None:
        """(F, 4, 4) LiDAR -> world at each cloud's stamp (the nearest pose message); None
        when the bag has no pose topic."""
        if not self._poses:
            return None
        stamps = np.array([s for s, _, _ in self._poses])
        return np.stack(
            [self._poses[int(np.argmin(np.abs(stamps - s)))][2] @ self.extrinsic for s in self._stamps]
        )
