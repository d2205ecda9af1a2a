"""The vendor readers' one packet walk (`soar_client.udp_pcap`): a capture as tcpdump writes it on
other links (`-i any`'s Linux cooked headers, v1 and v2; a VLAN-tagged port; raw IP) or in the
other byte order or in nanoseconds, or as Wireshark saves it (pcapng), reads as the same frames;
an unknown link type is one clear error."""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from soar_client.livox import LivoxRecording
from soar_client.udp_pcap import RecordingError, vendor_reader

sys.path.insert(0, str(Path(__file__).parent))
from test_livox_reader import _capture


def _relink(src: Path, dst: Path, link: int, wrap, order: str = "<", ns: bool = False) -> Path:
    """``src``'s Ethernet frames as ``wrap(ip packet)`` on ``link``, in ``order``, us or ns."""
    data = src.read_bytes()
    magic = 0xA1B23C4D if ns else 0xA1B2C3D4
    out, at = [struct.pack(order + "IHHiIII", magic, 2, 4, 0, 0, 65535, link)], 24
    while at < len(data):
        sec, frac, size, _ = struct.unpack_from("<IIII", data, at)
        frame = wrap(data[at + 16 + 14 : at + 16 + size])  # the IPv4 packet after Ethernet
        out.append(
            struct.pack(order + "IIII", sec, frac * 1000 if ns else frac, len(frame), len(frame)) + frame
        )
        at += 16 + size
    dst.write_bytes(b"".join(out))
    return dst


LINKS = {
    "vlan": (1, lambda ip: b"\xff" * 6 + b"\x00" * 6 + b"\x81\x00\x00\x05\x08\x00" + ip),
    "sll": (113, lambda ip: b"\x00\x00\x00\x01\x00\x06" + b"\x00" * 8 + b"\x08\x00" + ip),
    "sll2": (276, lambda ip: b"\x08\x00\x00\x00\x00\x00\x00\x02\x00\x01\x00\x06" + b"\x00" * 8 + ip),
    "raw": (101, lambda ip: ip),
}


@pytest.mark.parametrize("name", [*LINKS, "big-endian-ns"])
def test_other_links_byte_orders_and_clocks_read_as_the_same_frames(tmp_path: Path, name: str) -> None:
    src, _ = _capture(tmp_path / "eth.pcap", "mid360-high")
    link, wrap = LINKS.get(name, LINKS["raw"])
    big = name == "big-endian-ns"
    other = _relink(src, tmp_path / f"{name}.pcap", link, wrap, ">" if big else "<", ns=big)
    want, got = list(LivoxRecording(src).frames()), list(LivoxRecording(other).frames())
    assert vendor_reader(other) is LivoxRecording and len(got) == len(want) == 3
    for (s0, a), (s1, b) in zip(want, got, strict=True):
        assert abs(s0 - s1) < 1e-6
        np.testing.assert_array_equal(a.points, b.points)


def _pcapng(src: Path, dst: Path, order: str = "<") -> Path:
    """``src``'s packets as Wireshark writes them: a section header, an interface (Ethernet,
    nanosecond clock: if_tsresol 9), a block of another kind, then one enhanced packet each."""
    data, at = src.read_bytes(), 24

    def block(kind: int, body: bytes) -> bytes:
        body += bytes(-len(body) % 4)
        return (
            struct.pack(order + "II", kind, 12 + len(body)) + body + struct.pack(order + "I", 12 + len(body))
        )

    out = [block(0x0A0D0D0A, struct.pack(order + "IHHq", 0x1A2B3C4D, 1, 0, -1))]
    out.append(
        block(1, struct.pack(order + "HHI", 1, 0, 65535) + struct.pack(order + "HHB3x", 9, 1, 9) + bytes(4))
    )
    out.append(block(5, b"statistics"))
    while at < len(data):
        sec, frac, size, _ = struct.unpack_from("<IIII", data, at)
        ns = sec * 10**9 + frac * 1000
        head = struct.pack(order + "IIIII", 0, ns >> 32, ns & 0xFFFFFFFF, size, size)
        out.append(block(6, head + data[at + 16 : at + 16 + size]))
        at += 16 + size
    dst.write_bytes(b"".join(out))
    return dst


@pytest.mark.parametrize("order", ["<", ">"])
def test_a_pcapng_reads_as_the_same_frames(tmp_path: Path, order: str) -> None:
    src, _ = _capture(tmp_path / "eth.pcap", "avia-dual")
    ng = _pcapng(src, tmp_path / "wireshark.pcap", order)
    want, got = list(LivoxRecording(src).frames()), list(LivoxRecording(ng).frames())
    assert vendor_reader(ng) is LivoxRecording and len(got) == len(want) == 3
    for (s0, a), (s1, b) in zip(want, got, strict=True):
        assert abs(s0 - s1) < 1e-6
        np.testing.assert_array_equal(a.points, b.points)
    from soar.data.recording import read_frame
    from soar_client.replay import read_recording

    named = ng.rename(tmp_path / "wireshark.pcapng")  # as Wireshark names it
    assert len(read_recording(named)) == 3
    np.testing.assert_array_equal(read_frame(named, 1).points, want[1][1].points)
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(named.read_bytes()[:-50])
    with pytest.raises(RecordingError, match="truncated"):
        list(LivoxRecording(cut).frames())


def test_an_unknown_link_is_a_clear_error(tmp_path: Path) -> None:
    from soar_client import udp_pcap

    src, _ = _capture(tmp_path / "eth.pcap", "mid360-high")
    usb = _relink(src, tmp_path / "usb.pcap", 189, lambda ip: ip)
    with pytest.raises(RecordingError, match="link type 189, not Ethernet"):
        next(udp_pcap.payloads(usb))
    assert vendor_reader(usb) is None


def test_a_damaged_capture_is_frames_or_one_clear_error(tmp_path: Path) -> None:
    """Bytes overwritten at random (1 to 200 of them) and files cut anywhere, in captures of every
    vendor reader, classic and pcapng: each gives frames or one RecordingError, never another
    exception (a seeded draw, so a failure repeats)."""
    import random

    from test_hesai_reader import _xt32
    from test_robosense_reader import _capture as robosense

    captures = [
        _capture(tmp_path / "livox.pcap", "avia-dual")[0],
        robosense(tmp_path / "rs32.pcap", "RS32"),
        robosense(tmp_path / "rs16.pcap", "RS16", difop=False),
        _xt32(tmp_path / "xt32.pcap"),
    ]
    captures.append(_pcapng(captures[1], tmp_path / "rs32-ng.pcap", ">"))
    rng, outcomes = random.Random(7), {"frames": 0, "error": 0, "not a vendor's": 0}
    for src in captures:
        data = src.read_bytes()
        for _ in range(12):
            b = bytearray(data)
            for _ in range(rng.choice([1, 20, 200])):
                b[rng.randrange(len(b))] = rng.randrange(256)
            damaged = tmp_path / "damaged.pcap"
            damaged.write_bytes(bytes(b[: rng.randrange(len(b))] if rng.random() < 0.3 else b))
            if (reader := vendor_reader(damaged)) is None:
                outcomes["not a vendor's"] += 1
                continue
            try:
                list(reader(damaged).frames())
                outcomes["frames"] += 1
            except RecordingError:
                outcomes["error"] += 1
    assert outcomes["frames"] and outcomes["error"], outcomes
