"""RoboSense mechanical LiDAR pcaps, the 1,248-byte MSOP/DIFOP family: RS-LiDAR-16/32, RS-Helios (-16P),
RS-Bpearl V3/V4, decoded with numpy after rs_driver's (BSD-3) packed structs and constants: decoder.hpp's
RSMsopHeaderV1, decoder_RS16/RS32/RSHELIOS/RSHELIOS_16P/RSBP.hpp, block_iterator.hpp, chan_angles.hpp. Frames:
each rotation's points (rs_driver's sensor frame: x forward, y left, z up; metres) and times in the sweep. The
model (rs_driver is told it): Helios by the MSOP id, Bpearl V4 by header type/model 3/4 (as rs_driver), 16
lasers by a packet's azimuth step at the DIFOP's rpm, RS32 from Bpearl V3 by the DIFOP's angle units. With no
DIFOP in its first 5,000 packets an RS16 takes nominal beams (+-15 deg by 2; 10 Hz, single return); other
models' per-unit angles are unknown: an error. Left out: a restricted FOV's blind-zone timing, intensities."""

from __future__ import annotations

import calendar
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from soar_client.codec_bits import DecodedScan
from soar_client.udp_pcap import PcapRecording, RecordingError, payloads, rotations, sniff

__all__ = ["RecordingError", "RoboSenseRecording", "is_robosense_pcap"]

V1_ID, HELIOS_ID, DIFOP_ID = (bytes.fromhex(h) for h in ("55aa050a5aa550a0", "55aa055a", "a5ff005a11115555"))
c = np.arange(32)  # a block's channels
_MODELS = {  # lasers, then mm (float: uint16 x int wraps): unit, range kept, lens RX, RZ; block, firing us
    "RS16": (16, 5.0, 400, 230e3, 38.25, 0, 55.5, 2.8 * (c % 16) + 55.5 * (c // 16)),
    "RS32": (32, 5.0, 400, 230e3, 39.97, 0, 55.52, 1.44 * (2 * (c % 16) + (c % 16 == 15) + c // 16)),
    "Bpearl": (
        32,
        5.0,
        100,
        150e3,
        14.73,
        94.27,
        55.52,
        1.28 * (2 * (c % 8) + c // 16) + 25.68 * (c // 8 % 2),
    ),
    "Bpearl V4": (32, 2.5, 100, 150e3, 16.19, 95.71, 55.56, np.round(1.668 * c, 2)),
    "Helios": (32, 2.5, 100, 180e3, 34.98, 0, 55.56, 1.73 * c),
    "Helios-16P": (16, 2.5, 100, 180e3, 34.98, 0, 55.56, 1.73 * c),
}
_BLOCKS = np.dtype([("id", ">u2"), ("az", ">u2"), ("u", [("d", ">u2"), ("r", "u1")], (32,))])
_LOOK, _MOST = 5000, 12 * 3000  # packets searched for a DIFOP (1 Hz); blocks with no wrap (5 Hz dual: 7,200)


def _is_msop(p: bytes) -> bool:
    return len(p) == 1248 and (p[:8] == V1_ID or p[:4] == HELIOS_ID) and p[42:44] == b"\xff\xee"


def is_robosense_pcap(path: str | Path) -> bool:
    """Whether ``path`` is a classic pcap whose first packets are RoboSense MSOP (point) data."""
    return sniff(path, _is_msop)


class RoboSenseRecording(PcapRecording):
    def __init__(self, path: str | Path) -> None:
        self.path, msop, difop = Path(path), b"", b""
        if not is_robosense_pcap(self.path):
            raise RecordingError(f"{self.path}: not a RoboSense pcap (no 1,248-byte MSOP packets)")
        for k, (_, p) in enumerate(payloads(self.path, strict=False)):
            msop, difop = msop or (p if _is_msop(p) else b""), difop or (p if p[:8] == DIFOP_ID else b"")
            if (msop and difop) or k >= _LOOK:
                break
        difop = difop if len(difop) == 1248 else b""
        rps = (int.from_bytes(difop[8:10], "big") if difop else 0) / 60 or 10  # rs_driver: rpm 0 is 600
        self.dual, self.id = bool(difop) and difop[300] == 0, msop[:8] if msop[:8] == V1_ID else HELIOS_ID
        az = np.frombuffer(msop, _BLOCKS, 12, 42)["az"].astype(float)  # a firing moves 2 * rps (0.01 deg)
        sixteen = not (az[0::2] == az[1::2]).all() and (self.dual or np.median(np.diff(az) % 36000) > 3 * rps)
        ang = np.frombuffer(difop[468:660] or bytes(192), [("s", "u1"), ("v", ">u2")])  # RSCalibrationAngle
        raw = np.where(ang["s"] == 0, 1.0, -1.0) * ang["v"]
        div = 1000 if np.abs(raw).max() > 9000 else 100  # RS32's in 0.001 deg, others' (<= 90) in 0.01
        v1 = "RS16" if sixteen else "RS32" if div == 1000 else "Bpearl"
        v1 = "Bpearl V4" if msop[31:33] == b"\x03\x04" else v1  # as rs_driver tells it
        self.model = v1 if self.id == V1_ID else "Helios-16P" if sixteen else "Helios"
        self.n, self.unit, self.near, self.far, self.rx, self.rz, blk, tss = _MODELS[self.model]
        vert, horiz = raw[: self.n] / div, raw[32 : 32 + self.n] / div  # 32 vertical, 32 horizontal
        if self.model == "RS16":  # 3-byte magnitudes, lasers 0-7 downward
            mag = np.frombuffer(difop[1165:1213], "u1").reshape(-1, 3) @ [65536, 256, 1] / 1e4
            mag = mag if difop else 15.0 - 2 * (c[:16] % 8)
            vert, horiz = np.where(c[:16] < 8, -mag, mag), np.zeros(16)
        elif not difop or (ang["s"][: self.n] == 0xFF).any():
            raise RecordingError(f"{self.path}: no DIFOP (beam angles) in its first {_LOOK} packets")
        fire, self.k = (2 if self.n == 16 and not self.dual else 1), (2 if self.n == 32 and self.dual else 1)
        tss = tss[c % 16] if self.n == 16 and self.dual else tss  # k: blocks a firing (its returns)
        self.share = tss / (blk * fire)  # of the way to the next firing
        self.gap = round(36000 * rps * blk * fire * 1e-6)  # 0.01 deg between firings
        self.times = (blk * fire * (np.arange(12) // self.k)[:, None] + tss) * 1e-6  # in a packet (s)
        self.vert, self.horiz = np.radians(vert[c % self.n]), horiz[c % self.n] * 100
        self.sign = -1 if self.model.startswith("Bpearl") and difop[337] else 1  # rs_driver's reversal

    def frames(self) -> Iterator[tuple[float, DecodedScan]]:
        """(the rotation's host time, its points and times) for each whole rotation."""
        msop = lambda p: len(p) == 1248 and p[:2] == b"\x55\xaa"  # noqa: E731  (not DIFOP nor others)
        return rotations(self.path, msop, self._decode, self.model, _MOST)

    def _decode(self, p: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        b = np.frombuffer(p, _BLOCKS, 12, 42)
        if p[: len(self.id)] != self.id or (b["id"] != 0xFFEE).any() or (b["az"] >= 36000).any():
            raise ValueError("its ids or azimuths")
        if self.id == HELIOS_ID or self.model == "Bpearl V4":  # seconds, then microseconds
            t0 = int.from_bytes(p[20:26], "big") + int.from_bytes(p[26:30], "big") * 1e-6
        else:  # year from 2000, month, day, hour, minute, second, ms, us; an unset month 0 reads 1
            y, mo, d, hh, mi, s, ms, us = struct.unpack(">6B2H", p[20:30])
            t0 = calendar.timegm((2000 + y, min(max(mo, 1), 12), d, hh, mi, s)) + ms * 1e-3 + us * 1e-6
        az = b["az"].astype(np.float64)
        gap = np.append(np.diff(az[:: self.k]) % 36000, np.inf)
        gap = np.repeat(np.where(gap <= 100, gap, self.gap), self.k)[:, None]
        h = az[:, None] + gap * self.share  # each channel's azimuth (0.01 deg), then calibrated
        h, hc = np.radians(np.stack([h, h + self.horiz]) / 100) * self.sign
        keep = ((d := (raw := b["u"]["d"]) * self.unit) >= self.near) & (d <= self.far)  # mm
        if self.dual:  # a second return (the next block or units 16-31) repeating the first is dropped
            keep.reshape(-1, 2, self.n)[:, 1] &= np.diff(raw.reshape(-1, 2, self.n), axis=1)[:, 0] != 0
        xy = d * np.cos(self.vert) * np.exp(-1j * hc) + self.rx * np.exp(-1j * h)  # x + iy, clockwise
        xyz = np.stack([xy.real, xy.imag, d * np.sin(self.vert) + self.rz], -1) / 1000
        return az / 100, xyz.astype(np.float32), t0 + self.times, keep
