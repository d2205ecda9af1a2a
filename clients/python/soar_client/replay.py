"""Replaying a recorded flight through the service: `soar-client replay RECORDING --map ID`.

A recording in the native folder layout (docs/data.md: `scans/NNNNNN.bin` float32 xyz,
`poses.txt` timestamp + 3x4 sensor -> map pose per scan, optional `imu.txt` timestamp +
down vector + sigma) is streamed as the drone would stream it: in order, paced by its own
timestamps (`--rate 1`) or as fast as the server answers (`--rate max`), each scan with its
IMU gravity. The stream tracks by itself (its last fix is the next scan's prior). Read here
with numpy only, so the client needs no model package; other recording formats plug in as
readers yielding the same `RecordedScan`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from soar_client.results import StreamItem
from soar_client.sensor_image import SensorIntrinsics  # numpy only


@dataclass(frozen=True)
class RecordedScan:
    name: str
    time_s: float
    points: np.ndarray  # (N, 3) float32, sensor frame
    pose: np.ndarray | None  # (4, 4) ground truth, sensor -> map, when recorded
    gravity: tuple[float, float, float] | None
    gravity_sigma_deg: float = 1.0
    sensor: SensorIntrinsics | None = None  # a known sensor's scan goes as sensor-range
    ranges: np.ndarray | None = None  # (beams, columns) metres of ``sensor``, 0: no return

    def query(self) -> tuple[np.ndarray, dict[str, Any]]:
        """The points and keywords ``Client.localize`` takes: a known sensor's organized image
        with ``sensor=`` and ``ranges=`` (sensor-range), else the (N, 3) points."""
        if self.sensor is None or self.ranges is None:
            return self.points, {}
        grid, on = np.zeros((*self.ranges.shape, 3), np.float32), self.ranges > 0
        grid[on] = self.sensor.points(self.ranges[on], np.flatnonzero(on))
        return grid, {"sensor": self.sensor, "ranges": self.ranges}


def read_native(folder: Path) -> list[RecordedScan]:
    """The scans of a native recording folder, in name order, with poses and IMU gravity."""
    folder = Path(folder)
    scans = sorted((folder / "scans").glob("*.bin"))
    if not scans:
        raise ValueError(f"{folder}: no scans/*.bin (a native recording folder has scans/ and poses.txt)")
    times = np.arange(len(scans), dtype=np.float64)
    poses: list[np.ndarray | None] = [None] * len(scans)
    if (folder / "poses.txt").is_file():
        table = np.loadtxt(folder / "poses.txt", ndmin=2)
        if len(table) == len(scans) and table.shape[1] in (12, 13):
            if table.shape[1] == 13:
                times, table = table[:, 0], table[:, 1:]
            for i, row in enumerate(table):
                pose = np.eye(4)
                pose[:3, :4] = row.reshape(3, 4)
                poses[i] = pose
    gravity: list[tuple[float, float, float] | None] = [None] * len(scans)
    sigmas = [1.0] * len(scans)
    if (folder / "imu.txt").is_file():
        imu = np.loadtxt(folder / "imu.txt", ndmin=2)
        if len(imu) == len(scans) and imu.shape[1] >= 4:
            for i, row in enumerate(imu):
                gravity[i] = (float(row[1]), float(row[2]), float(row[3]))
                sigmas[i] = float(row[4]) if imu.shape[1] > 4 else 1.0
    out = []
    for i, path in enumerate(scans):
        raw = np.fromfile(path, dtype="<f4")
        if raw.size % 3:
            raise ValueError(f"{path}: not float32 x, y, z triples")
        out.append(
            RecordedScan(path.stem, float(times[i]), raw.reshape(-1, 3), poses[i], gravity[i], sigmas[i])
        )
    return out


def _down(g: np.ndarray | None) -> tuple[float, float, float] | None:
    return None if g is None else (float(g[0]), float(g[1]), float(g[2]))


def read_recording(path: Path, topic: str | None = None, metadata: Path | None = None) -> list[RecordedScan]:
    """A native folder (``read_native``), a ROS bag (``.bag``, ``.db3``, ``.mcap``, a ROS 2 bag
    folder; ``topic``: its cloud topic) or an Ouster ``.pcap``/``.osf`` (``metadata``: its
    sensor JSON where it is not beside the pcap; the client's optional
    readers: ground truth from the bag's odometry, or from the recording's
    ``<stem>_poses_kitti.txt``; gravity from their IMU)."""
    from soar_client.rosbag import is_bag  # numpy only: rosbags comes when a bag is opened
    from soar_client.udp_pcap import vendor_reader

    path = Path(path)
    suffix = path.suffix.lower()
    if path.is_dir() and not is_bag(path):
        return read_native(path)
    if is_bag(path):
        from soar_client.rosbag import BagRecording

        bag = BagRecording(path, cloud_topic=topic)
        poses = bag.poses()
        scans = []
        for b in bag.frames():
            pose, g = None if poses is None else poses[b.index], _down(b.gravity)
            scans.append(
                RecordedScan(
                    f"{b.index:06d}", b.timestamp, b.scan.points, pose, g, 1.0, bag.intrinsics, b.ranges
                )
            )
        return scans
    if (vendor := vendor_reader(path)) is not None:
        reader = vendor(path)
        frames = enumerate(reader.frames())
        return [
            RecordedScan(f"{i:06d}", t, s.points, None, _down(reader.gravity_at(t))) for i, (t, s) in frames
        ]
    if suffix in (".pcap", ".osf"):
        from soar_client.ouster import OusterRecording

        truth = path.with_name(path.stem + "_poses_kitti.txt")
        table = np.loadtxt(truth, ndmin=2) if truth.is_file() else None
        scans = []
        for f in OusterRecording(path, metadata=metadata).frames():
            pose = None
            if table is not None and f.index < len(table) and table.shape[1] == 12:
                pose = np.eye(4)
                pose[:3, :4] = table[f.index].reshape(3, 4)
            g = _down(f.gravity)
            r = f.ranges if f.ranges2 is None else None  # sensor-range carries one return
            scans.append(
                RecordedScan(f"{f.index:06d}", f.timestamp, f.points(), pose, g, 1.0, f.intrinsics, r)
            )
        return scans
    raise ValueError(
        f"{path}: not a recording (a native folder, a ROS bag, an .osf, or an Ouster, Velodyne, Hesai, "
        "RoboSense or Livox .pcap)"
    )


def paced(
    scans: Sequence[RecordedScan], rate: float | None, clock=None, sleep=None
) -> Iterator[tuple[str, np.ndarray]]:
    """(request_id, points) at the recording's own pace times `rate` (None: as fast as asked)."""
    import time

    clock = clock or time.monotonic
    sleep = sleep or time.sleep
    start = clock()
    t0 = scans[0].time_s if scans else 0.0
    for s in scans:
        if rate:
            wait = start + (s.time_s - t0) / rate - clock()
            if wait > 0:
                sleep(wait)
        yield s.name, s.points


@dataclass
class ReplayRow:
    name: str
    status: str
    mode: str
    error_m: float  # nan without ground truth or pose
    latency_ms: float
    bytes_sent: int = 0  # the request(s) on the wire, a resend after a reconnect included


def row_for(item: StreamItem, truth: np.ndarray | None) -> ReplayRow:
    r = item.result
    if r is None:
        return ReplayRow(item.request_id, "error", "-", math.nan, item.latency_ms, item.bytes_sent)
    err = math.nan
    if truth is not None and r.success:
        err = float(np.linalg.norm(r.translation - truth[:3, 3]))
    return ReplayRow(
        item.request_id,
        r.status or ("localized" if r.success else "failed"),
        r.mode or "-",
        err,
        item.latency_ms,
        item.bytes_sent,
    )


def summary(rows: Sequence[ReplayRow], elapsed_s: float, ok_m: float = 5.0) -> dict[str, object]:
    lat = np.array([r.latency_ms for r in rows if r.status != "error"]) if rows else np.zeros(0)
    with_truth = [r for r in rows if not math.isnan(r.error_m) or r.status in ("failed", "error")]
    good = [r for r in with_truth if r.status == "localized" and r.error_m <= ok_m]
    modes: dict[str, int] = {}
    statuses: dict[str, int] = {}
    for r in rows:
        modes[r.mode] = modes.get(r.mode, 0) + 1
        statuses[r.status] = statuses.get(r.status, 0) + 1
    return {
        "scans": len(rows),
        "success_rate": len(good) / len(with_truth) if with_truth else math.nan,
        "statuses": statuses,
        "modes": modes,
        "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else math.nan,
        "latency_p90_ms": float(np.percentile(lat, 90)) if lat.size else math.nan,
        "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else math.nan,
        "elapsed_s": elapsed_s,
        "bytes_sent": sum(r.bytes_sent for r in rows),
    }


def print_row(row: ReplayRow, out: TextIO) -> None:
    err = "-" if math.isnan(row.error_m) else f"{row.error_m:7.2f}"
    out.write(f"{row.name:>12}  {row.status:<10} {row.mode:<8} {err:>8} m  {row.latency_ms:8.1f} ms\n")
    out.flush()


STATUS_COLOURS = {"localized": "tab:green", "uncertain": "tab:orange", "failed": "tab:red", "error": "black"}


def plot_trajectory(scans: Sequence[RecordedScan], items: dict[str, StreamItem], path: Path) -> bool:
    """Estimate against ground truth, top view, coloured by status; False without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(7, 7))
    truth = np.array([s.pose[:3, 3] for s in scans if s.pose is not None])
    if len(truth):
        ax.plot(truth[:, 0], truth[:, 1], "-", color="0.6", lw=1.5, label="ground truth")
    for status, colour in STATUS_COLOURS.items():
        pts = [
            it.result.translation
            for s in scans
            if (it := items.get(s.name)) is not None
            and it.result is not None
            and it.result.success
            and (it.result.status or "localized") == status
        ]
        if pts:
            xy = np.array(pts)
            ax.scatter(xy[:, 0], xy[:, 1], s=18, color=colour, label=f"estimate: {status}", zorder=3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("replay: estimate against ground truth")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True
