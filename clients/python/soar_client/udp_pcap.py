"""Classic pcaps of a LiDAR's UDP packets: the one packet walk the vendor readers (Velodyne,
Hesai, RoboSense, Livox) share, the sniffing that tells them apart, and the assembly of a
spinning sensor's firings into rotations."""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from soar_client.codec_bits import DecodedScan

SNIFF = 32  # packets looked at to tell a vendor's pcap


class RecordingError(ValueError):
    """A LiDAR pcap that cannot be read; the message says why."""


def payloads(path: Path, strict: bool = True) -> Iterator[tuple[float, bytes]]:
    """(host time, UDP payload) of each Ethernet/IPv4/UDP packet in a little-endian classic pcap
    (micro- or nanosecond); ``strict``: a cut-short file is an error, not a quiet end."""
    with open(path, "rb") as f:
        magic = f.read(24)[:4]
        if magic not in (b"\xd4\xc3\xb2\xa1", b"\x4d\x3c\xb2\xa1"):
            raise RecordingError(f"{path}: not a little-endian classic pcap")
        tick = 1e-6 if magic[0] == 0xD4 else 1e-9
        while len(head := f.read(16)) == 16:
            sec, frac, size = struct.unpack("<III", head[:12])
            frame = f.read(size)
            if len(frame) < size:
                if strict:
                    raise RecordingError(f"{path}: truncated (its last packet is cut short)")
                return
            if len(frame) >= 42 and frame[12:14] == b"\x08\x00" and frame[23] == 17:
                yield sec + frac * tick, frame[14 + 4 * (frame[14] & 15) + 8 :]
        if head and strict:
            raise RecordingError(f"{path}: truncated (a packet header is cut short)")


def sniff(path: str | Path, is_data: Callable[[bytes], bool]) -> bool:
    """Whether one of a pcap's first UDP payloads is the vendor's data (``is_data``)."""
    try:
        for k, (_, p) in enumerate(payloads(Path(path), strict=False)):
            if is_data(p):
                return True
            if k >= SNIFF:
                break
    except (OSError, RecordingError):
        return False
    return False


class PcapRecording:
    """What every vendor reader gives beside ``frames()``: a frame's gravity, where the sensor
    sends its IMU's packets (Livox); None for the spinners, which have none."""

    def gravity_at(self, stamp: float) -> np.ndarray | None:
        return None


Firing = tuple[float, float, np.ndarray, np.ndarray]  # host time, azimuth deg, points (L, 3), times (L,)


def rotations(path: Path, firings: Iterable[Firing], most: int) -> Iterator[tuple[float, DecodedScan]]:
    """(the rotation's host time, its points and per-point times from its first) for each whole
    rotation of a spinner's firings: the azimuth's first wrap starts the first, what follows
    the last is dropped, and more than ``most`` firings without a wrap is no rotation."""
    pts: list[np.ndarray] = []
    times: list[np.ndarray] = []
    stamp, last, started, count = 0.0, -1.0, False, 0
    for host, az, xyz, t in firings:
        if az < last - 180:  # the azimuth wrapped: a rotation ends
            if started and pts:
                tt = np.concatenate(times)
                yield stamp, DecodedScan(np.concatenate(pts), (tt - tt.min()).astype(np.float32))
            pts, times, started, count, stamp = [], [], True, 0, host
        last, count = az, count + 1
        if count > most:
            raise RecordingError(f"{path}: no rotation in {most} firings")
        if started and len(xyz):
            pts.append(xyz)
            times.append(t)


def vendor_reader(path: Path) -> Any:
    """The reader class of a Velodyne, Hesai, RoboSense or Livox pcap (``cls(path).frames()``
    gives (stamp, scan)), told apart by their packets; None for any other file (an Ouster pcap)."""
    from soar_client.hesai import HesaiRecording, is_hesai_pcap
    from soar_client.livox import LivoxRecording, is_livox_pcap
    from soar_client.robosense import RoboSenseRecording, is_robosense_pcap
    from soar_client.velodyne import VelodyneRecording, is_velodyne_pcap  # the decoder when opened

    for is_vendor, reader in (
        (is_velodyne_pcap, VelodyneRecording),
        (is_hesai_pcap, HesaiRecording),
        (is_robosense_pcap, RoboSenseRecording),
        (is_livox_pcap, LivoxRecording),
    ):
        if is_vendor(path):
            return reader
    return None
