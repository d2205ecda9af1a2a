"""Range images of real spinning sensors: their intrinsics, a server-side cache, a range coder.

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
``UnknownSensorError``, which tells the client to send the intrinsics again.

The range channel is coded as an image: empty cells in a bitmap, every filled cell
predicted from its causal neighbours in the filled grid (empty cells repeat their left
neighbour), the predictor chosen per 32-column block among left, plane
(left + up - up-left) and up, whichever the block's residuals cost least. A residual is
zigzag-mapped and split into a one-byte symbol (its bit length and the two bits below its
top bit, small values as themselves) that zstd's Huffman stage codes well, and its
remaining low bits, packed raw. Every stage decodes row by row with numpy (a segmented
cumulative sum per row), never point by point.
"""

from __future__ import annotations

import hashlib
import math
import struct
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from soar_client import codec_bits as bits
from soar_client.codec_bits import CodecError

# Intrinsics block: beams, columns, encoder0, encoder_step, T (3 x 4 row-major, float64),
# then per beam d (3 x float32), o (3 x float32, metres), shift (int16).
_INTR_HEAD = struct.Struct("<IIdd12d")
_ROW = np.dtype([("d", "<f4", 3), ("o", "<f4", 3), ("s", "<i2")])
SENSOR_ID_BYTES = 8
_LENGTHS = struct.Struct("<III")  # the bitmap's, the predictor choices' and the symbols' zstd frames
BLOCK = 32  # columns per predictor choice: 2 bits of side information per 32 cells
_PREDICTORS = ("left", "plane", "up")
_SMALL = 8  # zigzagged residuals below this are their own symbol
_SYMBOL_BASE = 64  # larger ones: 64 + 4 * (bit length - 2) + the two bits below the top bit
DEFAULT_CACHE_SENSORS = 64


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
        """An Ouster sensor's metadata (the JSON its SDK and ROS driver record, legacy or
        current layout) -> the same points as the SDK's ``XYZLut`` (sensor frame, metres)."""
        info = meta.get("lidar_data_format") or meta.get("data_format") or {}
        intr = meta.get("beam_intrinsics", meta)
        lidar = meta.get("lidar_intrinsics", meta)
        try:
            alt = np.deg2rad(np.asarray(intr["beam_altitude_angles"], np.float64))
            azi = -np.deg2rad(np.asarray(intr["beam_azimuth_angles"], np.float64))
            columns = int(info["columns_per_frame"])
            shift = np.asarray(info["pixel_shift_by_row"], np.int64)
            if "beam_to_lidar_transform" in intr:
                b2l = np.asarray(intr["beam_to_lidar_transform"], np.float64).reshape(4, 4)
                bx, bz = float(b2l[0, 3]), float(b2l[2, 3])
            else:
                bx, bz = float(intr["lidar_origin_to_beam_origin_mm"]), 0.0
            l2s = np.asarray(lidar["lidar_to_sensor_transform"], np.float64).reshape(4, 4)
        except (KeyError, TypeError, ValueError) as exc:
            raise CodecError(f"not Ouster sensor metadata: {exc!r}") from exc
        if alt.shape != azi.shape or alt.ndim != 1:
            raise CodecError("Ouster metadata: beam altitude and azimuth tables differ in length")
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


# ---------------------------------------------------------------- the range image coder


def _filled(q: np.ndarray, empty: np.ndarray) -> np.ndarray:
    """Each empty cell takes its left neighbour's (filled) value; 0 before a row's first return."""
    cols = np.arange(q.shape[1])[None, :]
    last = np.where(empty, -1, cols)
    np.maximum.accumulate(last, axis=1, out=last)
    taken = np.take_along_axis(q, np.maximum(last, 0), axis=1)
    return np.where(last >= 0, taken, 0)


def _neighbours(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    left = np.zeros_like(f)
    left[:, 1:] = f[:, :-1]
    up = np.zeros_like(f)
    up[1:] = f[:-1]
    upleft = np.zeros_like(f)
    upleft[1:, 1:] = f[:-1, :-1]
    return left, up, upleft


def _bit_length(u: np.ndarray) -> np.ndarray:
    """Bits needed for each non-negative integer (0 for 0); exact below 2^53 (frexp's
    exponent), far past any residual here."""
    return np.frexp(u.astype(np.float64))[1].astype(np.int64)


def _to_symbols(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zigzagged residuals -> (symbols uint8, extra bit counts, extra bits)."""
    k = _bit_length(u)
    big = u >= _SMALL
    extra = np.where(big, k - 3, 0)
    sym = np.where(big, _SYMBOL_BASE - 8 + 4 * k + ((u >> extra) & 3), u)  # 64 + 4 (k - 2) + top2
    low = u & ((np.int64(1) << extra) - 1)
    return sym.astype(np.uint8), extra, low


def _from_symbols(sym: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symbols -> (value without its low bits, extra bit counts)."""
    s = sym.astype(np.int64)
    big = s >= _SYMBOL_BASE
    if (s[~big] >= _SMALL).any():
        raise CodecError("range image holds an invalid residual symbol")
    t = s - _SYMBOL_BASE
    k = t // 4 + 2
    if big.any() and ((k[big] < 4).any() or (k[big] > 40).any()):
        raise CodecError("range image holds an invalid residual symbol")
    extra = np.where(big, k - 3, 0)
    head = np.where(big, (4 | (t & 3)) << extra, s)
    return head, extra


def _bit_positions(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every bit of every value: which value it belongs to and its shift (msb first)."""
    owner = np.repeat(np.arange(len(counts)), counts)
    start = np.cumsum(counts) - counts
    shift = counts[owner] - 1 - (np.arange(len(owner)) - start[owner])
    return owner, shift


def _pack_bits(values: np.ndarray, counts: np.ndarray) -> bytes:
    """Each value's ``count`` low bits, most significant first, packed end to end."""
    sel = np.flatnonzero(counts)
    owner, shift = _bit_positions(counts[sel])
    return np.packbits(((values[sel][owner] >> shift) & 1).astype(np.uint8)).tobytes()


def _unpack_bits(buf: bytes, counts: np.ndarray) -> np.ndarray:
    total = int(counts.sum())
    if len(buf) != (total + 7) // 8:
        raise CodecError(f"range image's residual bits are {len(buf)} bytes, {(total + 7) // 8} expected")
    flat = np.unpackbits(np.frombuffer(buf, np.uint8), count=total).astype(np.int64)
    sel = np.flatnonzero(counts)
    owner, shift = _bit_positions(counts[sel])
    values = np.zeros(len(counts), np.int64)
    values[sel] = np.bincount(owner, weights=(flat << shift).astype(np.float64), minlength=len(sel)).astype(
        np.int64
    )
    return values


def encode_ranges(q: np.ndarray, empty: np.ndarray, level: int) -> bytes:
    """(B, C) quantized ranges (int, >= 1 where filled) and the empty mask -> body."""
    beams, columns = q.shape
    # int32 arithmetic where the ranges allow it (all real ones at centimetre steps): half
    # the memory traffic of int64.
    wide = bool(q.size) and int(q.max()) >= 1 << 29
    f = _filled(q.astype(np.int64 if wide else np.int32), empty)
    left, up, upleft = _neighbours(f)
    res_left = f - left
    res_up = f - up
    res_plane = res_left - up + upleft
    residuals = (res_left, res_plane, res_up)  # as _PREDICTORS
    nblocks = -(-columns // BLOCK)
    pad = nblocks * BLOCK - columns
    filled = ~empty

    def block_cost(r: np.ndarray) -> np.ndarray:
        # About the bits a block's residuals take: their bit lengths, summed.
        c = np.frexp(np.abs(r).astype(np.float32))[1].astype(np.int16) * filled
        c = np.pad(c, ((0, 0), (0, pad))) if pad else c
        return c.reshape(beams, nblocks, BLOCK).sum(axis=2, dtype=np.int32)

    choice = np.argmin(np.stack([block_cost(r) for r in residuals]), axis=0).astype(np.uint8)  # (B, nblocks)
    per_cell = np.repeat(choice, BLOCK, axis=1)[:, :columns]
    r = np.where(per_cell == 0, res_left, np.where(per_cell == 1, res_plane, res_up))[filled].astype(np.int64)
    u = (r << 1) ^ (r >> 63)  # zigzag
    sym, counts, low = _to_symbols(u)
    bitmap = np.packbits(filled.reshape(-1)).tobytes()
    # Three zstd frames, not one: each gets Huffman tables fitted to its own bytes (about 4 %
    # smaller on real Ouster scans than one frame of all three).
    frames = [bits.compress(part, level) for part in (bitmap, choice.tobytes(), sym.tobytes())]
    return _LENGTHS.pack(*(len(f) for f in frames)) + b"".join(frames) + _pack_bits(low, counts)


def decode_ranges(body: bytes, beams: int, columns: int, count: int) -> np.ndarray:
    """Body -> (B, C) int64 quantized ranges, 0 in empty cells; every size checked."""
    if len(body) < _LENGTHS.size:
        raise CodecError("range image body is truncated")
    lengths = _LENGTHS.unpack_from(body, 0)
    if sum(lengths) > len(body) - _LENGTHS.size:
        raise CodecError(f"range image declares {sum(lengths)} bytes of frames, the body has {len(body)}")
    size = beams * columns
    nblocks = -(-columns // BLOCK)
    parts, off = [], _LENGTHS.size
    for n, expected in zip(lengths, ((size + 7) // 8, beams * nblocks, count), strict=True):
        parts.append(bits.decompress(body[off : off + n], expected))
        off += n
    filled = np.unpackbits(np.frombuffer(parts[0], np.uint8), count=size).astype(bool)
    if int(filled.sum()) != count:
        raise CodecError(f"range image marks {int(filled.sum())} cells filled, the header declares {count}")
    choice = np.frombuffer(parts[1], np.uint8).reshape(beams, nblocks)
    if (choice >= len(_PREDICTORS)).any():
        raise CodecError("range image names an unknown predictor")
    sym = np.frombuffer(parts[2], np.uint8)
    head, counts = _from_symbols(sym)
    u = head | _unpack_bits(body[off:], counts)
    r = (u >> 1) ^ -(u & 1)
    flat_res = np.zeros(size, np.int64)
    flat_res[filled] = r
    res = flat_res.reshape(beams, columns)
    valid = filled.reshape(beams, columns)
    mode = np.repeat(choice, BLOCK, axis=1)[:, :columns]
    # f[c] = f[c-1] + e[c] (left, plane and empty cells) or a reset to up[c] + r[c] (up): one
    # cumulative sum per row, restarted at each reset. Only the plane term needs the row above.
    reset = valid & (mode == 2)
    plane = valid & (mode == 1)
    base_e = np.where(valid & ~reset, res, 0)
    start = np.where(reset, np.arange(columns)[None, :], -1)
    np.maximum.accumulate(start, axis=1, out=start)
    has_reset = reset.any(axis=1)
    has_plane = plane.any(axis=1)
    f = np.zeros((beams, columns), np.int64)
    prev = np.zeros(columns, np.int64)
    up_step = np.zeros(columns, np.int64)
    for b in range(beams):
        e = base_e[b]
        if has_plane[b]:
            up_step[0] = prev[0]
            np.subtract(prev[1:], prev[:-1], out=up_step[1:])  # up - upleft
            e = e + plane[b] * up_step
        cs = f[b]
        np.cumsum(e, out=cs)
        if has_reset[b]:
            k = np.maximum(start[b], 0)
            cs += np.where(start[b] >= 0, prev[k] + res[b, k] - cs[k], 0)
        prev = cs
    q = np.where(valid, f, 0)
    if count and ((q[valid] <= 0).any() or (q[valid] >= 1 << 32).any()):
        raise CodecError("range image has a filled cell out of range (at or below 0, or past 2^32 steps)")
    return q
