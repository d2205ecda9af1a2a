"""Ouster recordings (pcap with its metadata JSON, or OSF) read through ouster-sdk.

An optional extra (``pip install 'soar-client[ouster]'``): ouster-sdk is imported only when a
recording is opened, so the light client never pays for it. A frame comes out as the
sensor gives it, destaggered: ranges (metres), reflectivity, per-column times, and the
``SensorIntrinsics`` that turn ranges into the SDK's own points (``XYZLut``) and that the
``sensor-range`` encoding sends once. IMU packets, where the recording has them, give each
frame a gravity direction (the mean accelerometer reading over the frame, rotated into the
sensor frame; a hovering drone's specific force points up).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soar_client.codec_bits import CodecError
from soar_client.sensor_image import SensorIntrinsics

SUFFIXES = (".pcap", ".osf")


class RecordingError(ValueError):
    """A recording that cannot be opened or read; the message says why."""


@dataclass(frozen=True)
class OusterFrame:
    index: int
    ranges: np.ndarray  # (beams, columns) metres, destaggered; 0: no return
    reflectivity: np.ndarray | None  # (beams, columns) uint8, destaggered
    column_times: np.ndarray  # (columns,) seconds since the frame's first column fired
    timestamp: float  # seconds: the first valid column's sensor timestamp
    intrinsics: SensorIntrinsics
    gravity: np.ndarray | None = None  # unit, pointing down, sensor frame (from the IMU)

    def organized_points(self) -> np.ndarray:
        """(beams, columns, 3) float32 points in the sensor frame, zeros where no return."""
        flat = self.ranges.reshape(-1)
        grid = self.intrinsics.points(flat).astype(np.float32)
        grid[flat <= 0] = 0.0
        return grid.reshape(*self.ranges.shape, 3)

    def points(self) -> np.ndarray:
        """(N, 3) float32 points of the returns, row-major."""
        cells = np.flatnonzero(self.ranges.reshape(-1) > 0)
        return self.intrinsics.points(self.ranges.reshape(-1)[cells], cells).astype(np.float32)

    def point_times(self) -> np.ndarray:
        """(N,) seconds within the sweep of each return, in ``points()``'s order."""
        cells = np.flatnonzero(self.ranges.reshape(-1) > 0)
        return self.column_times[self.intrinsics.measurement_columns().reshape(-1)[cells]]


def find_metadata(path: Path) -> Path | None:
    """The JSON beside a pcap that shares the longest prefix with its name (the SDK's rule)."""
    best, best_len = None, 0
    for cand in sorted(path.parent.glob("*.json")):
        n = 0
        for a, b in zip(cand.stem, path.stem, strict=False):
            if a != b:
                break
            n += 1
        if n > best_len:
            best, best_len = cand, n
    return best


def _sdk() -> Any:
    try:
        import ouster.sdk as sdk  # the optional extra
        from ouster.sdk import core
    except ImportError as exc:
        raise RecordingError(
            "reading Ouster recordings needs ouster-sdk: pip install 'soar-client[ouster]'"
        ) from exc
    return sdk, core


def intrinsics_of(info: Any) -> SensorIntrinsics:
    """ouster-sdk's ``SensorInfo`` (any metadata version it reads) -> ``SensorIntrinsics``."""
    b2l = np.asarray(info.beam_to_lidar_transform, np.float64).reshape(4, 4)
    meta = {
        "beam_altitude_angles": list(info.beam_altitude_angles),
        "beam_azimuth_angles": list(info.beam_azimuth_angles),
        "beam_to_lidar_transform": b2l.reshape(-1).tolist(),
        "lidar_to_sensor_transform": np.asarray(info.lidar_to_sensor_transform).reshape(-1).tolist(),
        "data_format": {
            "columns_per_frame": int(info.format.columns_per_frame),
            "pixel_shift_by_row": list(info.format.pixel_shift_by_row),
        },
    }
    return SensorIntrinsics.from_ouster(meta)


class OusterRecording:
    """Frames (and IMU samples) of one Ouster sensor in a pcap or OSF file."""

    def __init__(self, path: str | Path, metadata: str | Path | None = None) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() not in SUFFIXES or not self.path.is_file():
            raise RecordingError(f"{self.path}: not an Ouster recording ({' or '.join(SUFFIXES)} file)")
        self.metadata = Path(metadata) if metadata else None
        if self.metadata is None and self.path.suffix.lower() == ".pcap":
            self.metadata = find_metadata(self.path)
            if self.metadata is None:
                raise RecordingError(f"{self.path}: no metadata JSON beside it; pass metadata=")
        self._sdk, self._core = _sdk()
        source = self._open()
        try:
            self.info = source.sensor_info[0]
            self.intrinsics = intrinsics_of(self.info)
        except (CodecError, AttributeError, IndexError) as exc:
            raise RecordingError(f"{self.path}: unusable sensor metadata ({exc})") from exc
        finally:
            source.close()
        self._imu: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _open(self, packets: bool = False) -> Any:
        meta = [str(self.metadata)] if self.metadata else None
        opener = self._sdk.open_packet_source if packets else self._sdk.open_source
        kwargs: dict[str, Any] = {"meta": meta} if meta else {}
        if not packets:
            kwargs["sensor_idx"] = 0
        try:
            return opener(str(self.path), **kwargs)
        except Exception as exc:  # the SDK raises RuntimeError, ValueError, its own kinds
            raise RecordingError(f"{self.path}: ouster-sdk cannot open it ({exc})") from exc

    def imu(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps s, accel (N, 3) m/s^2, gyro (N, 3)), sensor timestamps, IMU frame; empty
        arrays for a recording without IMU packets (OSF keeps none)."""
        if self._imu is not None:
            return self._imu
        stamps, accel, gyro = [], [], []
        if self.path.suffix.lower() == ".pcap":
            source = self._open(packets=True)
            try:
                for item in source:
                    pkt = item[1] if isinstance(item, tuple) else item
                    if isinstance(pkt, self._core.ImuPacket):
                        stamps.append(float(np.asarray(pkt.accel_ts()).reshape(-1)[0]) * 1e-9)
                        accel.append(np.asarray(pkt.accel(), np.float64).reshape(-1)[:3])
                        gyro.append(np.asarray(pkt.gyro(), np.float64).reshape(-1)[:3])
            finally:
                source.close()
        self._imu = (
            np.asarray(stamps, np.float64),
            np.asarray(accel, np.float64).reshape(-1, 3),
            np.asarray(gyro, np.float64).reshape(-1, 3),
        )
        return self._imu

    def _gravity(self, t0: float, t1: float) -> np.ndarray | None:
        stamps, accel, _ = self.imu()
        if len(stamps) == 0:
            return None
        inside = (stamps >= t0 - 0.05) & (stamps <= t1 + 0.05)
        sel = accel[inside] if inside.any() else accel[[int(np.argmin(np.abs(stamps - t0)))]]
        up = sel.mean(axis=0)
        if np.linalg.norm(up) < 1e-6:
            return None
        rot = np.asarray(self.info.imu_to_sensor_transform, np.float64).reshape(4, 4)[:3, :3]
        down = -(rot @ up)
        return down / np.linalg.norm(down)

    def frames(self) -> Iterator[OusterFrame]:
        core = self._core
        source = self._open()
        try:
            for i, item in enumerate(source):
                frame = item[0] if isinstance(item, list | tuple) or hasattr(item, "valid_frames") else item
                yield self._frame(i, frame, core)
        except RecordingError:
            raise
        except Exception as exc:
            raise RecordingError(f"{self.path}: ouster-sdk cannot read a frame ({exc})") from exc
        finally:
            source.close()

    def _frame(self, index: int, frame: Any, core: Any) -> OusterFrame:
        if frame is None:
            raise RecordingError(f"{self.path}: frame {index} is missing")
        rng = core.destagger(self.info, frame.field("RANGE"))
        refl = None
        if frame.has_field("REFLECTIVITY"):
            refl = core.destagger(self.info, frame.field("REFLECTIVITY")).astype(np.uint8)
        ts = np.asarray(frame.timestamp, np.float64)
        valid_ts = ts[ts > 0]
        first = float(valid_ts.min()) if len(valid_ts) else 0.0
        col_t = np.where(ts > 0, (ts - first) * 1e-9, 0.0)
        stamp = first * 1e-9
        return OusterFrame(
            index=index,
            ranges=np.asarray(rng, np.float64) / 1000.0,
            reflectivity=refl,
            column_times=col_t,
            timestamp=stamp,
            intrinsics=self.intrinsics,
            gravity=self._gravity(stamp, stamp + float(col_t.max(initial=0.0))),
        )

    def frame(self, index: int) -> OusterFrame:
        for f in self.frames():
            if f.index == index:
                return f
        raise RecordingError(f"{self.path}: no frame {index}")
