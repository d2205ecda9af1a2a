"""pcaps of a LiDAR's UDP packets: the one packet walk the vendor readers (Velodyne,
Hesai, RoboSense, Livox) share, the sniffing that tells them apart, and the assembly of a
spinning sensor's firings into rotations."""

from __future__ import annotations

import io
import itertools
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from soar_client.codec_bits import DecodedScan

SNIFF = 32  # packets looked at to tell a vendor's pcap


class RecordingError(ValueError):
    """A LiDAR pcap that cannot be read; the message says why."""


# A pcap's link type -> bytes before the IPv4 header and where the EtherType is (None: raw IP):
# Ethernet, Linux cooked v1 and v2 (`tcpdump -i any`), raw IPv4.
_LINKS = {1: (14, 12), 113: (16, 14), 276: (20, 0), 101: (0, None), 228: (0, None)}
_MAGICS = {b"\xd4\xc3\xb2\xa1": ("<", 1e-6), b"\x4d\x3c\xb2\xa1": ("<", 1e-9)}
_MAGICS |= {m[::-1]: (">", tick) for m, (_, tick) in _MAGICS.items()}


def payloads(path: Path, strict: bool = True) -> Iterator[tuple[float, bytes]]:
    """(host time, UDP payload) of each IPv4/UDP packet (Ethernet, VLAN-tagged or not, Linux
    cooked or raw IP) in a classic pcap (micro- or nanosecond, either byte order) or a pcapng
    (Wireshark's); ``strict``: a cut-short file is an error, not a quiet end."""
    with open(path, "rb") as f:
        for stamp, link, frame in _records(path, f, strict):
            if link not in _LINKS:
                raise RecordingError(f"{path}: link type {link}, not Ethernet, Linux cooked or raw IP")
            ip, ether = _LINKS[link]
            vlan = 4 * (link == 1 and frame[12:14] == b"\x81\x00")  # an 802.1Q tag before the EtherType
            at = ip + vlan
            if ether is not None and frame[ether + vlan : ether + vlan + 2] != b"\x08\x00":
                continue  # not IPv4
            if len(frame) >= at + 28 and frame[at] >> 4 == 4 and frame[at + 9] == 17:  # UDP
                yield stamp, frame[at + 4 * (frame[at] & 15) + 8 :]


def _cut(path: Path, strict: bool, what: str) -> None:
    if strict:
        raise RecordingError(f"{path}: truncated ({what} is cut short)")


def _records(path: Path, f: io.BufferedReader, strict: bool) -> Iterator[tuple[float, int, bytes]]:
    """(time, link type, frame) of each packet record."""
    head = f.read(24)
    if head[:4] == b"\x0a\x0d\x0d\x0a":
        yield from _pcapng(path, f, strict)
        return
    if head[:4] not in _MAGICS or len(head) < 24:
        raise RecordingError(f"{path}: not a classic pcap or a pcapng")
    order, tick = _MAGICS[head[:4]]
    link = struct.unpack(order + "I", head[20:24])[0] & 0xFFFF
    while len(rec := f.read(16)) == 16:
        sec, frac, size = struct.unpack(order + "III", rec[:12])
        if len(frame := f.read(size)) < size:
            return _cut(path, strict, "its last packet")
        yield sec + frac * tick, link, frame
    if rec:
        _cut(path, strict, "a packet header")


def _pcapng(path: Path, f: io.BufferedReader, strict: bool) -> Iterator[tuple[float, int, bytes]]:
    """pcapng's blocks: section headers (their byte order), interfaces (link type and clock
    resolution, option 9) and enhanced packets; others skipped."""
    f.seek(0)
    order, links = "<", list[tuple[int, float]]()
    while len(block := f.read(8)) == 8:
        if block[:4] == b"\x0a\x0d\x0d\x0a":  # a new section: its byte-order magic says how to read it
            order, links = "<" if f.peek(4)[:4] == b"\x4d\x3c\x2b\x1a" else ">", []
        kind, size = struct.unpack(order + "II", block)
        if size < 12 or size % 4:
            raise RecordingError(f"{path}: a pcapng block of {size} bytes")
        if len(body := f.read(size - 8)) < size - 8:
            return _cut(path, strict, "its last block")
        if kind == 1:  # interface description: link type, then options
            tick, at = 1e-6, 8
            while at + 4 <= len(body) - 4 and (code := struct.unpack_from(order + "H", body, at)[0]):
                n = struct.unpack_from(order + "H", body, at + 2)[0]
                if code == 9 and n:  # if_tsresol: 10^-v, or 2^-v with the top bit
                    tick = 2.0 ** -(body[at + 4] & 127) if body[at + 4] & 128 else 10.0 ** -body[at + 4]
                at += 4 + (n + 3) // 4 * 4
            links.append((struct.unpack_from(order + "H", body)[0], tick))
        elif kind == 6 and len(body) >= 24:  # enhanced packet: interface, time high/low, captured length
            iface, hi, lo, cap = struct.unpack_from(order + "IIII", body)
            if iface >= len(links):
                raise RecordingError(f"{path}: a packet of interface {iface}, not described")
            yield ((hi << 32) | lo) * links[iface][1], links[iface][0], body[20 : 20 + cap]
    if block:
        _cut(path, strict, "a block header")


def sniff(path: str | Path, is_data: Callable[[bytes], bool]) -> bool:
    """Whether one of a pcap's first UDP payloads is the vendor's data (``is_data``)."""
    try:
        return any(is_data(p) for _, p in itertools.islice(payloads(Path(path), strict=False), SNIFF + 1))
    except (OSError, RecordingError):
        return False


class PcapRecording:
    """What every vendor reader gives beside ``frames()``: a frame's gravity, where the sensor
    sends its IMU's packets (Livox); None for the spinners, which have none."""

    def gravity_at(self, stamp: float) -> np.ndarray | None:
        return None


Firings = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # azimuths, points, times, which kept


def rotations(
    path: Path, is_data: Callable[[bytes], bool], decode: Callable[[bytes], Firings], what: str, most: int
) -> Iterator[tuple[float, DecodedScan]]:
    """(the rotation's host time, its points and per-point times from its first) for each whole
    rotation of a spinner's data packets (``is_data``; ``decode``: each firing's azimuth in
    degrees, points (L, 3), times (L,) and which of them to keep, a ValueError saying why not
    ``what``'s): the azimuth's first wrap starts the first, what follows the last is dropped,
    and more than ``most`` firings without a wrap is no rotation."""
    pts: list[np.ndarray] = []
    times: list[np.ndarray] = []
    stamp, last, started, count = 0.0, -1.0, False, 0
    for k, (host, p) in enumerate(payloads(path)):
        if not is_data(p):
            continue  # another port's packets (GPS, PTP, the sensor's status)
        try:
            azimuths, xyz, t, keep = decode(p)
        except ValueError as exc:
            raise RecordingError(f"{path}: packet {k} is not {what} data ({exc})") from None
        for b, az in enumerate(azimuths.tolist()):
            if az < last - 180:  # the azimuth wrapped: a rotation ends
                if started and pts:
                    tt = np.concatenate(times)
                    yield stamp, DecodedScan(np.concatenate(pts), (tt - tt.min()).astype(np.float32))
                pts, times, started, count, stamp = [], [], True, 0, host
            last, count = az, count + 1
            if count > most:
                raise RecordingError(f"{path}: no rotation in {most} firings")
            if started and keep[b].any():
                pts.append(xyz[b][keep[b]])
                times.append(t[b][keep[b]])


def vendor_reader(path: Path) -> Any:
    """The reader class of a Velodyne, Hesai, RoboSense or Livox pcap (``cls(path).frames()``
    gives (stamp, scan)), told apart by their packets; None for any other file (an Ouster pcap,
    a bag: only a ``.pcap`` or ``.pcapng`` is read)."""
    if Path(path).suffix.lower() not in (".pcap", ".pcapng"):
        return None
    from soar_client.hesai import HesaiRecording, is_hesai_pcap
    from soar_client.livox import LivoxRecording, is_livox_pcap
    from soar_client.robosense import RoboSenseRecording, is_robosense_pcap
    from soar_client.velodyne import VelodyneRecording, is_velodyne_pcap  # the decoder when opened

    vendors = ((is_velodyne_pcap, VelodyneRecording), (is_hesai_pcap, HesaiRecording),
               (is_robosense_pcap, RoboSenseRecording), (is_livox_pcap, LivoxRecording))  # fmt: skip
    return next((reader for is_vendor, reader in vendors if is_vendor(path)), None)
