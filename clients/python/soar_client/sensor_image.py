"""Real spinning sensors: their intrinsics, and the decoder's cache of the ones it was sent.

A real sensor's beams are not on one ring of fixed angles: an Ouster fires each beam at its
own azimuth offset from a beam origin about 15 mm off the spin axis, and a destaggered
image shifts each beam's columns. ``SensorIntrinsics`` holds the general per-beam model,

    point(b, c) = T @ Rz(theta_m) @ (r * d_b + o_b),   m = (c - shift_b) mod columns,
    theta_m = encoder0 + encoder_step * m,

with ``d_b`` the beam's unit direction and ``o_b`` its origin offset at encoder angle 0
(both in the LiDAR's rotating frame), ``T`` the LiDAR -> sensor transform and ``shift_b``
the column shift of a destaggered image. Ouster metadata (``from_ouster``) and any other
spinner's per-beam table (``from_beam_table``) map onto it exactly.

The intrinsics travel once: a payload carries a sensor id (the first 8 bytes of the
intrinsics block's BLAKE2b, so equal intrinsics always get the same id and a corrupt
block is caught) and, when asked, the block itself; the server keeps the blocks it has
seen in a bounded ``SensorCache`` and answers an id it does not hold with
``UnknownSensorError``, which tells the client to send the intrinsics again. The range
channel itself is coded by ``soar_client.range_coder``.
"""

from __future__ import annotations

import hashlib
import math
import re
import struct
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from soar_client.codec_bits import CodecError

# Intrinsics block: beams, columns, encoder0, encoder_step, T (3 x 4 row-major, float64),
# then per beam d (3 x float32), o (3 x float32, metres), shift (int16).
_INTR_HEAD = struct.Struct("<IIdd12d")
_ROW = np.dtype([("d", "<f4", 3), ("o", "<f4", 3), ("s", "<i2")])
SENSOR_ID_BYTES = 8
DEFAULT_CACHE_SENSORS = 64


_OUSTER_PARTS = "sensor_info beam_intrinsics imu_intrinsics lidar_intrinsics config_params lidar_data_format"
_OUSTER_PARTS += " calibration_status"  # the nested layout's parts: all of them, or none (flat)
_OUSTER_LIDAR_TO_SENSOR = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 36.18, 0, 0, 0, 1]  # the SDK's default


def _numbers(value: list, what: str, n: int | None = None, kind: type | tuple = (int, float)) -> np.ndarray:
    """A JSON list of (``n``) numbers, as the SDK takes them: no strings, booleans or nulls."""
    ok = isinstance(value, list) and n in (None, len(value))
    if not ok or not all(isinstance(v, kind) and not isinstance(v, bool) for v in value):
        raise CodecError(f"{what} must be {n or 'some'} numbers, not {str(value)[:50]}")
    return np.asarray(value, np.float64)


class UnknownSensorError(CodecError):
    """The payload names a sensor id this decoder holds no intrinsics for."""


def sensor_id_hex(sensor_id: int) -> str:
    return f"{sensor_id:016x}"


@dataclass(frozen=True, eq=False)
class SensorIntrinsics:
    """A spinning LiDAR's geometry (see the module docstring); lengths in metres."""

    directions: np.ndarray  # (B, 3) unit beam directions at encoder angle 0, LiDAR frame
    origins: np.ndarray  # (B, 3) beam origin offsets at encoder angle 0, LiDAR frame, metres
    columns: int
    encoder0_rad: float = 0.0
    encoder_step_rad: float = 0.0  # 0: 2 pi / columns
    pixel_shift: np.ndarray | None = None  # (B,) int, destaggered column shift; None: 0
    lidar_to_sensor: np.ndarray | None = None  # (4, 4), metres; None: identity
    block: bytes = field(init=False, repr=False)
    sensor_id: int = field(init=False)

    def __post_init__(self) -> None:
        d = np.asarray(self.directions, np.float64)
        o = np.asarray(self.origins, np.float64)
        if d.ndim != 2 or d.shape[1] != 3 or d.shape[0] == 0 or o.shape != d.shape:
            raise CodecError(f"directions and origins must both be (beams, 3), got {d.shape} and {o.shape}")
        if not (np.isfinite(d).all() and np.isfinite(o).all()):
            raise CodecError("beam directions and origins must be finite")
        if np.abs(np.linalg.norm(d, axis=1) - 1.0).max() > 1e-5:
            raise CodecError("beam directions must be unit vectors")
        beams = d.shape[0]
        cols = int(self.columns)
        if not 0 < cols < 1 << 20:
            raise CodecError(f"columns must be in [1, 2^20), got {self.columns}")
        step = float(self.encoder_step_rad) or 2.0 * math.pi / cols
        if not (math.isfinite(step) and math.isfinite(float(self.encoder0_rad))):
            raise CodecError("encoder angles must be finite")
        shift = np.zeros(beams, np.int64) if self.pixel_shift is None else np.asarray(self.pixel_shift)
        if shift.shape != (beams,) or shift.dtype.kind not in "iu" or np.abs(shift).max(initial=0) >= cols:
            raise CodecError(f"pixel_shift must be {beams} integers with |shift| < {cols}")
        t = np.eye(4) if self.lidar_to_sensor is None else np.asarray(self.lidar_to_sensor, np.float64)
        if t.shape != (4, 4) or not np.isfinite(t).all():
            raise CodecError("lidar_to_sensor must be a finite 4 x 4 matrix")
        if np.abs(t[:3, :3]).max() > 1.0 + 1e-6 or np.abs(t[:3, :3] @ t[:3, :3].T - np.eye(3)).max() > 1e-6:
            raise CodecError("lidar_to_sensor's rotation must be orthonormal")
        # Everything is stored as it travels (float32 beams, int16 shifts), so the client's
        # and the server's copies compute the same points.
        rows = np.empty(beams, dtype=_ROW)
        rows["d"], rows["o"], rows["s"] = d, o, shift
        head = _INTR_HEAD.pack(beams, cols, float(self.encoder0_rad), step, *t[:3, :4].reshape(-1))
        block = head + rows.tobytes()
        set_ = object.__setattr__
        set_(self, "directions", rows["d"].astype(np.float64))
        set_(self, "origins", rows["o"].astype(np.float64))
        set_(self, "columns", cols)
        set_(self, "encoder_step_rad", step)
        set_(self, "pixel_shift", rows["s"].astype(np.int64))
        set_(self, "lidar_to_sensor", t)
        set_(self, "block", block)
        set_(self, "sensor_id", int.from_bytes(hashlib.blake2b(block, digest_size=8).digest(), "little"))

    @property
    def beams(self) -> int:
        return int(self.directions.shape[0])

    # ---- constructors --------------------------------------------------------------------
    @classmethod
    def from_block(cls, block: bytes) -> SensorIntrinsics:
        if len(block) < _INTR_HEAD.size:
            raise CodecError("sensor intrinsics block is truncated")
        beams, cols, enc0, step, *t = _INTR_HEAD.unpack_from(block, 0)
        if beams == 0 or len(block) != block_bytes(beams):
            raise CodecError(f"sensor intrinsics block of {len(block)} bytes does not hold {beams} beams")
        rows = np.frombuffer(block, dtype=_ROW, count=beams, offset=_INTR_HEAD.size)
        tf = np.eye(4)
        tf[:3, :4] = np.array(t).reshape(3, 4)
        return cls(rows["d"], rows["o"], cols, enc0, step, rows["s"].astype(np.int64), tf)

    @classmethod
    def from_beam_table(
        cls,
        elevations_deg: np.ndarray,
        azimuth_offsets_deg: np.ndarray,
        columns: int,
        *,
        vertical_offsets_m: np.ndarray | None = None,
        horizontal_offsets_m: np.ndarray | None = None,
        encoder0_deg: float = 0.0,
        clockwise: bool = False,
        pixel_shift: np.ndarray | None = None,
        lidar_to_sensor: np.ndarray | None = None,
    ) -> SensorIntrinsics:
        """Any spinner's per-beam calibration table (Velodyne, Hesai, Robosense style):
        elevation, azimuth offset and the beam origin's vertical and horizontal offsets;
        column c fires at encoder0 +/- c * 360 / columns degrees."""
        el = np.deg2rad(np.asarray(elevations_deg, np.float64))
        az = np.deg2rad(np.asarray(azimuth_offsets_deg, np.float64))
        d = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], axis=1)
        o = np.zeros_like(d)
        if horizontal_offsets_m is not None:  # along the beam's horizontal normal
            h = np.asarray(horizontal_offsets_m, np.float64)
            o[:, 0], o[:, 1] = -h * np.sin(az), h * np.cos(az)
        if vertical_offsets_m is not None:
            o[:, 2] = np.asarray(vertical_offsets_m, np.float64)
        step = 2.0 * math.pi / columns * (-1.0 if clockwise else 1.0)
        return cls(d, o, columns, math.radians(encoder0_deg), step, pixel_shift, lidar_to_sensor)

    @classmethod
    def from_ouster(cls, meta: dict) -> SensorIntrinsics:
        """Ouster metadata (the JSON its SDK and ROS driver record, firmware 1.12 on, nested or flat)
        -> the SDK's ``XYZLut`` points (sensor frame, metres). Read and checked as the SDK does: one
        layout; a missing data format (1.12, 1.13) from ``lidar_mode`` and the product line."""
        nested = [k for k in _OUSTER_PARTS.split() if k in meta]
        if 0 < len(nested) < len(_OUSTER_PARTS.split()):
            lacks = ", ".join(k for k in _OUSTER_PARTS.split() if k not in meta)
            raise CodecError(f"Ouster metadata mixes the nested and the flat layout (it lacks {lacks})")

        def part(key: str) -> dict:  # a nested part, or the flat document (1.12: an error string)
            v = meta.get(key) if nested else meta.get("data_format") if key == "lidar_data_format" else meta
            return v if isinstance(v, dict) else {}

        intr, fmt, lidar = part("beam_intrinsics"), part("lidar_data_format"), part("lidar_intrinsics")
        mode, prod = part("config_params").get("lidar_mode"), str(part("sensor_info").get("prod_line") or "")
        try:
            columns = int(fmt.get("columns_per_frame") or str(mode).split("x")[0])
            named = re.match(r"\w+-(?:\d+|DOME)(?:-MAX)?-(\d+)", prod)  # OS-1-16-A0: 16 beams
            beams = int(fmt.get("pixels_per_column") or (named[1] if named else 64 if mode else 0))
            beams = beams or len(intr["beam_altitude_angles"])
            if not (0 < columns <= 4096 and 0 < beams <= 256):  # Ouster's: up to 128 x 4096
                raise CodecError(f"a {beams} x {columns} frame (beams x columns), beyond 256 x 4096")
            alt = np.deg2rad(_numbers(intr["beam_altitude_angles"], "beam_altitude_angles", beams))
            azi = -np.deg2rad(_numbers(intr["beam_azimuth_angles"], "beam_azimuth_angles", beams))
            k = 3 * columns // 512  # the SDK's default shifts (1.12, 1.13); zeros up to the beam count
            shift = fmt.get("pixel_shift_by_row", [3 * k, 2 * k, k, 0] * 16 if mode else [])
            shift = _numbers(shift, "pixel_shift_by_row", kind=int)[:beams].astype(np.int64)
            shift = np.pad(shift, (0, beams - len(shift)))
            origin = {"OS-0-": 27.67, "OS-1-": 15.806, "OS-2-": 13.762}.get(prod[:5], 12.163)  # the SDK's
            bx, bz = float(intr.get("lidar_origin_to_beam_origin_mm", origin)), 0.0
            if "beam_to_lidar_transform" in intr:
                bx, bz = _numbers(intr["beam_to_lidar_transform"], "beam_to_lidar_transform", 16)[[3, 11]]
            l2s = lidar.get("lidar_to_sensor_transform", _OUSTER_LIDAR_TO_SENSOR)
            l2s = _numbers(l2s, "lidar_to_sensor_transform", 16).reshape(4, 4)
        except (KeyError, TypeError, ValueError) as exc:
            why = exc if isinstance(exc, CodecError) else repr(exc)
            raise CodecError(f"not Ouster sensor metadata: {why}") from exc
        # The SDK's model (ouster_core xyzlut.cpp): direction (cos(te + ta) cos phi,
        # sin(te + ta) cos phi, sin phi), offset Rz(te) (bx, 0, bz) - n * direction with n
        # the beam origin's distance, te = 2 pi - m 2 pi / columns; millimetres -> metres.
        n = math.hypot(bx, bz) / 1000.0
        d = np.stack([np.cos(azi) * np.cos(alt), np.sin(azi) * np.cos(alt), np.sin(alt)], axis=1)
        o = np.array([bx / 1000.0, 0.0, bz / 1000.0])[None, :] - n * d
        t = l2s.copy()
        t[:3, 3] /= 1000.0
        return cls(d, o, columns, 2.0 * math.pi, -2.0 * math.pi / columns, shift, t)

    # ---- geometry ------------------------------------------------------------------------
    def measurement_columns(self) -> np.ndarray:
        """(B, C) measurement (firing) column of each destaggered cell."""
        c = np.arange(self.columns)[None, :]
        assert self.pixel_shift is not None
        return (c - self.pixel_shift[:, None]) % self.columns

    def points(self, ranges: np.ndarray, cells: np.ndarray | None = None) -> np.ndarray:
        """Ranges (metres) of cells (flat row-major indices; all cells if None) -> (N, 3)
        float64 points in the sensor frame."""
        idx = np.arange(self.beams * self.columns) if cells is None else np.asarray(cells)
        b, c = np.divmod(idx, self.columns)
        assert self.pixel_shift is not None and self.lidar_to_sensor is not None
        m = (c - self.pixel_shift[b]) % self.columns
        theta = self.encoder0_rad + self.encoder_step_rad * np.arange(self.columns)
        cm, sm = np.cos(theta)[m], np.sin(theta)[m]  # one angle per firing column
        r = np.asarray(ranges, np.float64).reshape(-1)
        d, o = self.directions, self.origins
        # Elementwise, not (N, 3) @ (3, 3): a tiny matmul goes through threaded BLAS.
        px, py, pz = r * d[b, 0] + o[b, 0], r * d[b, 1] + o[b, 1], r * d[b, 2] + o[b, 2]
        x, y = cm * px - sm * py, sm * px + cm * py
        t = self.lidar_to_sensor
        out = np.empty((len(r), 3))
        for k in range(3):
            out[:, k] = t[k, 0] * x + t[k, 1] * y + t[k, 2] * pz + t[k, 3]
        return out

    def ranges_from_points(self, grid: np.ndarray, tolerance: float = 0.005) -> np.ndarray:
        """An organized (B, C, 3) scan in the sensor frame -> (B, C) ranges (0 where empty).

        The inverse of ``points``: r = (Rz(-theta) T^-1 p - o) . d. Refuses a scan these
        intrinsics do not describe (a point further than ``tolerance`` m from its ray)."""
        g = np.asarray(grid, np.float64)
        if g.shape != (self.beams, self.columns, 3):
            raise CodecError(f"scan of shape {g.shape} does not fit a {self.beams} x {self.columns} sensor")
        flat = g.reshape(-1, 3)
        valid = np.isfinite(flat).all(axis=1) & (np.abs(flat).sum(axis=1) > 0)
        cells = np.flatnonzero(valid)
        b, c = np.divmod(cells, self.columns)
        assert self.pixel_shift is not None and self.lidar_to_sensor is not None
        m = (c - self.pixel_shift[b]) % self.columns
        theta = self.encoder0_rad + self.encoder_step_rad * np.arange(self.columns)
        cm, sm = np.cos(theta)[m], np.sin(theta)[m]
        t = self.lidar_to_sensor
        p = [flat[cells, k] - t[k, 3] for k in range(3)]
        lx, ly, lz = (t[0, k] * p[0] + t[1, k] * p[1] + t[2, k] * p[2] for k in range(3))  # R^T (p - t)
        d, o = self.directions, self.origins
        qx, qy, qz = cm * lx + sm * ly - o[b, 0], -sm * lx + cm * ly - o[b, 1], lz - o[b, 2]
        r = qx * d[b, 0] + qy * d[b, 1] + qz * d[b, 2]
        off2 = (qx - r * d[b, 0]) ** 2 + (qy - r * d[b, 1]) ** 2 + (qz - r * d[b, 2]) ** 2
        if len(off2) and off2.max() > tolerance**2:
            raise CodecError(
                f"scan is not on this sensor's rays (a point {math.sqrt(off2.max()):.3f} m off its beam); "
                "check the intrinsics, or use zstd-q"
            )
        out = np.zeros(self.beams * self.columns)
        out[cells] = np.maximum(r, 0.0)
        return out.reshape(self.beams, self.columns)


def block_bytes(beams: int) -> int:
    """The length of an intrinsics block for ``beams`` beams."""
    return _INTR_HEAD.size + _ROW.itemsize * beams


class SensorCache:
    """The intrinsics a decoder has been sent, by sensor id: bounded, least recently used
    out first, safe to share between threads."""

    def __init__(self, capacity: int = DEFAULT_CACHE_SENSORS) -> None:
        if capacity < 1:
            raise ValueError("a sensor cache holds at least one sensor")
        self.capacity = capacity
        self._items: OrderedDict[int, SensorIntrinsics] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, intrinsics: SensorIntrinsics) -> None:
        with self._lock:
            self._items[intrinsics.sensor_id] = intrinsics
            self._items.move_to_end(intrinsics.sensor_id)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def get(self, sensor_id: int) -> SensorIntrinsics:
        with self._lock:
            found = self._items.get(sensor_id)
            if found is not None:
                self._items.move_to_end(sensor_id)
                return found
        raise UnknownSensorError(
            f"unknown sensor id {sensor_id_hex(sensor_id)}: this server holds no intrinsics for it "
            f"(never sent, or out of its cache of {self.capacity} sensors); resend the scan with the "
            "sensor's intrinsics (SensorEncoder.forget() makes the next payload carry them)"
        )

    def __contains__(self, sensor_id: int) -> bool:
        with self._lock:
            return sensor_id in self._items

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


# The process's cache: the server's decoder and the in-process tools share it.
SENSORS = SensorCache()
