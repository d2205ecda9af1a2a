"""RoboSense pcaps (`soar_client.robosense`): captures written here packet by packet in rs_driver's
layout (MSOP: a 42-byte header with the time at byte 20, 12 blocks of FF EE, a big-endian azimuth in
0.01 deg and 32 distance/intensity units; DIFOP: rpm, return mode and the beam angles as each model's
DIFOP struct has them) read as whole rotations at the ranges and beam angles sent, times in the firing
order of rs_driver's tables, the DIFOP's calibration applied, the model told from the packets; other
vendors' pcaps are not taken for RoboSense's nor its for theirs; a cut or corrupt one is an error."""

from __future__ import annotations

import gzip
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from support.pcaps import write_pcap

from soar_client.hesai import is_hesai_pcap
from soar_client.robosense import RecordingError, RoboSenseRecording, is_robosense_pcap
from soar_client.velodyne import is_velodyne_pcap

DATA = Path(__file__).resolve().parents[1] / "data"
OUSTER = DATA / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n1.pcap"
sys.path.insert(0, str(Path(__file__).parent))
from test_velodyne_reader import _vlp16  # noqa: E402  (the Velodyne capture its test writes)

LASERS = {"RS16": 16, "RS32": 32, "Bpearl": 32, "Bpearl V4": 32, "Helios": 32, "Helios-16P": 16}
RES = {
    "RS16": 0.005,
    "RS32": 0.005,
    "Bpearl": 0.005,
    "Bpearl V4": 0.0025,
    "Helios": 0.0025,
    "Helios-16P": 0.0025,
}
BLOCK_US = {
    "RS16": 55.5,
    "RS32": 55.52,
    "Bpearl": 55.52,
    "Bpearl V4": 55.56,
    "Helios": 55.56,
    "Helios-16P": 55.56,
}
LENS = {"RS16": (0.03825, 0), "RS32": (0.03997, 0), "Bpearl": (0.01473, 0.09427)}  # rs_driver's RX, RZ
LENS.update({"Bpearl V4": (0.01619, 0.09571), "Helios": (0.03498, 0), "Helios-16P": (0.03498, 0)})
RS32_FIRING_US = [0.00, 2.88, 5.76, 8.64, 11.52, 14.40, 17.28, 20.16, 23.04, 25.92, 28.80, 31.68, 34.56]
RS32_FIRING_US += [37.44, 40.32, 44.64, 1.44, 4.32, 7.20, 10.08, 12.96, 15.84, 18.72, 21.60, 24.48, 27.36]
RS32_FIRING_US += [30.24, 33.12, 36.00, 38.88, 41.76, 46.08]  # decoder_RS32.hpp's firing_tss
BLOCK = np.dtype([("id", ">u2"), ("az", ">u2"), ("u", [("d", ">u2"), ("r", "u1")], (32,))])


def _beams(model: str, shift: float = 0.0) -> np.ndarray:
    """A unit's vertical angles (deg) as its DIFOP would carry them."""
    if LASERS[model] == 16:
        return np.r_[-15 + 2 * np.arange(8), 15 - 2 * np.arange(8)] + shift
    top, bottom = {"RS32": (15, -25), "Helios": (15, -55), "Bpearl": (89.5, 0.5), "Bpearl V4": (89.5, 0.5)}[
        model
    ]
    return np.linspace(top, bottom, 32) + shift


def _angles(a: np.ndarray, unit: float) -> bytes:
    return b"".join(struct.pack(">BH", int(v < 0), round(abs(v) * unit)) for v in np.resize(a, 32))


def _difop(
    model: str, vert: np.ndarray, horiz: np.ndarray | None, dual: bool, reverse: bool = False
) -> bytes:
    p = bytearray(1248)
    p[:8], p[8:10], p[300] = bytes.fromhex("a5ff005a11115555"), struct.pack(">H", 600), 0 if dual else 1
    p[337] = int(reverse)
    horiz = np.zeros(32) if horiz is None else horiz
    if model == "RS16":  # 3-byte magnitudes in 0.0001 deg, lasers 0-7 downward
        p[1165:1213] = b"".join(round(abs(v) * 1e4).to_bytes(3, "big") for v in vert)
    else:
        unit = 1000 if model == "RS32" else 100
        p[468:564], p[564:660] = _angles(vert, unit), _angles(horiz, unit)
    return bytes(p)


def _capture(
    path: Path,
    model: str = "RS32",
    dual: bool = False,
    difop: bool = True,
    vert: np.ndarray | None = None,
    horiz: np.ndarray | None = None,
    reverse: bool = False,
    range_m: float = 10.0,
) -> Path:
    """Two turns at 10 Hz from 90 deg: 1,800 firings a turn 0.2 deg apart, every first return at
    ``range_m``, every second (dual return) at 12 m on odd firings and a repeat of the first on even ones."""
    n, res = LASERS[model], RES[model]
    fires, returns = (2 if n == 16 and not dual else 1), (2 if dual else 1)
    units = np.full((1800 * 2 + 24, returns, n), round(range_m / res), np.uint16)
    if dual:
        units[1::2, 1] = round(12 / res)
    az = (9000 + 20 * np.arange(len(units))) % 36000
    if n == 16:  # a block is two firings, or one firing's two returns
        blocks_d, blocks_az = units.reshape(-1, 32), az[::fires] if not dual else az
    else:  # a block is one firing's return
        blocks_d, blocks_az = units.reshape(-1, 32), np.repeat(az, returns)
    packets = (
        [(999.0, _difop(model, _beams(model) if vert is None else vert, horiz, dual, reverse))]
        if difop
        else []
    )
    block_s = BLOCK_US[model] * 1e-6 * fires / returns * (2 if n == 16 and dual else 1)
    for k in range(len(blocks_az) // 12):
        b = np.zeros(12, BLOCK)
        b["id"], b["az"], b["u"]["d"], b["u"]["r"] = (
            0xFFEE,
            blocks_az[12 * k : 12 * k + 12],
            blocks_d[12 * k : 12 * k + 12],
            50,
        )
        t = 1.7e9 + 12 * k * block_s
        header = bytearray(42)
        if model.startswith("Helios"):
            header[:4], header[20:30] = (
                bytes.fromhex("55aa055a"),
                struct.pack(">HII", 0, int(t), round(t % 1 * 1e6)),
            )
        else:
            header[:8] = bytes.fromhex("55aa050a5aa550a0")
            ymd = struct.pack(
                ">6B2H", 24, 11, 29, 3, 22, 7, round(t % 1 * 1e6) // 1000, round(t % 1 * 1e6) % 1000
            )
            header[20:30] = (
                struct.pack(">HII", 0, int(t), round(t % 1 * 1e6)) if model == "Bpearl V4" else ymd
            )
            header[31:33] = b"\x03\x04" if model == "Bpearl V4" else b"\x03\x01"
        packets.append((1000 + 12 * k * block_s, bytes(header) + b.tobytes() + bytes(6)))
    return write_pcap(path, packets)


def _off(a: np.ndarray, b: np.ndarray) -> float:
    """The largest difference of two azimuths (deg), across the wrap."""
    return float(np.abs((np.asarray(a) - b + 180) % 360 - 180).max())


def _unlens(model: str, points: np.ndarray, az_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Range, elevation and azimuth (deg, clockwise) of points without rs_driver's lens-centre offset."""
    rx, rz = LENS[model]
    h = np.radians(az_deg)
    x, y, z = points[:, 0] - rx * np.cos(h), points[:, 1] + rx * np.sin(h), points[:, 2] - rz
    rho = np.hypot(x, y)
    return np.hypot(rho, z), np.degrees(np.arctan2(z, rho)), np.degrees(np.arctan2(-y, x)) % 360


@pytest.mark.parametrize("model", list(LASERS))
def test_a_capture_reads_as_rotations_at_the_ranges_and_beams_sent(tmp_path: Path, model: str) -> None:
    path = _capture(tmp_path / "rs.pcap", model)
    assert is_robosense_pcap(path) and not is_hesai_pcap(path) and not is_velodyne_pcap(path)
    rec = RoboSenseRecording(path)
    assert rec.model == model
    frames = list(rec.frames())
    assert len(frames) == 1  # the capture starts at 90 deg: one whole turn between two wraps
    _, scan = frames[0]
    n = LASERS[model]
    assert len(scan.points) == 1800 * n and scan.points.dtype == np.float32
    az = np.degrees(np.arctan2(-scan.points[:, 1], scan.points[:, 0])) % 360  # near enough for the lens term
    r, el, az = _unlens(model, scan.points.astype(np.float64), az)
    np.testing.assert_allclose(r, 10.0, atol=0.01)
    np.testing.assert_allclose(el.reshape(-1, 32), np.resize(_beams(model), (len(el) // 32, 32)), atol=0.01)
    first = az.reshape(-1, 32)[:, 0]  # a block's channel 0 fires at its azimuth
    assert _off(first, np.arange(len(first)) * (0.4 if n == 16 else 0.2)) < 0.01
    assert scan.times is not None and scan.times.min() == 0.0 and abs(scan.times.max() - 0.1) < 1e-3


def test_times_follow_rs_drivers_firing_order_and_azimuths_its_interpolation(tmp_path: Path) -> None:
    _, scan = next(RoboSenseRecording(_capture(tmp_path / "rs32.pcap")).frames())
    assert scan.times is not None
    np.testing.assert_allclose(scan.times[:32], np.array(RS32_FIRING_US) * 1e-6, atol=5e-7)  # a 1.7e9 s clock
    block = scan.times.reshape(-1, 32)[:, 0]
    np.testing.assert_allclose(np.diff(block), 55.52e-6, atol=1.5e-6)  # a block a firing (the header: us)
    az = np.degrees(np.arctan2(-scan.points[:32, 1], scan.points[:32, 0]))
    _, _, az = _unlens("RS32", scan.points[:32].astype(np.float64), az)
    assert _off(az, 0.2 * np.array(RS32_FIRING_US) / 55.52) < 0.01  # towards the next block's
    _, rs16 = next(RoboSenseRecording(_capture(tmp_path / "rs16.pcap", "RS16")).frames())
    assert rs16.times is not None  # a block is two firings of the 16 lasers, 2.8 us apart
    np.testing.assert_allclose(
        rs16.times[:32], (2.8 * (np.arange(32) % 16) + 55.5 * (np.arange(32) // 16)) * 1e-6, atol=5e-7
    )


@pytest.mark.parametrize("model", ["RS32", "RS16", "Helios", "Helios-16P"])
def test_dual_return_keeps_both_but_a_repeat(tmp_path: Path, model: str) -> None:
    rec = RoboSenseRecording(_capture(tmp_path / "rs.pcap", model, dual=True))
    assert rec.model == model and rec.dual
    frames = list(rec.frames())
    assert len(frames) == 1
    scan, n = frames[0][1], LASERS[model]
    assert len(scan.points) == 1800 * n * 3 // 2  # the second returns of even firings repeat the first
    az = np.degrees(np.arctan2(-scan.points[:, 1], scan.points[:, 0])) % 360
    r, el, _ = _unlens(model, scan.points.astype(np.float64), az)
    assert np.sum(np.abs(r - 12) < 0.01) == 900 * n and np.sum(np.abs(r - 10) < 0.01) == 1800 * n
    assert np.abs(el[:, None] - _beams(model)).min(axis=1).max() < 0.01
    assert scan.times is not None and abs(scan.times.max() - 0.1) < 1e-3


def test_the_difops_calibration_is_applied_and_rs16_alone_reads_without_one(tmp_path: Path) -> None:
    def elevations(path: Path, model: str) -> np.ndarray:
        _, scan = next(RoboSenseRecording(path).frames())
        p = scan.points[:32].astype(np.float64)
        return _unlens(model, p, np.degrees(np.arctan2(-p[:, 1], p[:, 0])))[1]

    odd = _beams("RS32") + np.linspace(-0.5, 0.5, 32)  # a non-nominal unit
    np.testing.assert_allclose(elevations(_capture(tmp_path / "a.pcap", vert=odd), "RS32"), odd, atol=0.01)
    odd16 = _beams("RS16", 0.37)
    got = elevations(_capture(tmp_path / "b.pcap", "RS16", vert=odd16), "RS16")
    np.testing.assert_allclose(got, np.resize(odd16, 32), atol=0.01)
    nominal = elevations(_capture(tmp_path / "c.pcap", "RS16", difop=False), "RS16")
    np.testing.assert_allclose(nominal, np.resize(_beams("RS16"), 32), atol=0.01)
    horiz = np.linspace(-8, 8, 32)  # horizontal offsets turn each channel's azimuth
    _, scan = next(RoboSenseRecording(_capture(tmp_path / "d.pcap", horiz=horiz)).frames())
    h = np.radians(0.2 * np.array(RS32_FIRING_US) / 55.52)
    xy = scan.points[:32, 0] + 1j * scan.points[:32, 1] - 0.03997 * np.exp(-1j * h)
    assert _off(np.degrees(np.angle(np.conj(xy) * np.exp(-1j * h))), horiz) < 0.01
    _, normal = next(RoboSenseRecording(_capture(tmp_path / "e.pcap", "Bpearl")).frames())
    _, mirrored = next(RoboSenseRecording(_capture(tmp_path / "f.pcap", "Bpearl", reverse=True)).frames())
    azimuth = [np.degrees(np.arctan2(-s.points[:, 1], s.points[:, 0])) for s in (normal, mirrored)]
    assert _off(azimuth[1], -azimuth[0]) < 0.01  # the DIFOP's reversal flag turns it the other way
    with pytest.raises(RecordingError, match="no DIFOP"):
        RoboSenseRecording(_capture(tmp_path / "f.pcap", difop=False))


def test_other_pcaps_are_not_robosenses_and_a_cut_or_corrupt_one_is_an_error(tmp_path: Path) -> None:
    hesai = tmp_path / "xt16.pcap"
    hesai.write_bytes(gzip.decompress((DATA / "hesai" / "PandarXT16_one_rotation.pcap.gz").read_bytes()))
    for other in (hesai, _vlp16(tmp_path / "v.pcap"), OUSTER, tmp_path / "none"):
        assert not is_robosense_pcap(other)
    with pytest.raises(RecordingError, match="not a RoboSense"):
        RoboSenseRecording(OUSTER)
    data = _capture(tmp_path / "x.pcap").read_bytes()
    (tmp_path / "cut.pcap").write_bytes(data[:-100])
    with pytest.raises(RecordingError, match="truncated"):
        list(RoboSenseRecording(tmp_path / "cut.pcap").frames())
    bad = bytearray(data)
    msop = 24 + (16 + 42 + 1248) + 16 + 42  # the pcap header, the DIFOP packet, the first MSOP's payload
    bad[msop + 42 + 100 * 5] = 0  # its block 5's FF EE
    (tmp_path / "bad.pcap").write_bytes(bytes(bad))
    with pytest.raises(RecordingError, match="packet 1 is not RS32 data"):
        list(RoboSenseRecording(tmp_path / "bad.pcap").frames())


def test_the_products_routes_open_a_robosense_pcap(tmp_path: Path) -> None:
    """`soar-client replay`, `soar localize --frame` and `soar map build --recording` (with a
    --trajectory: a pcap has no poses) take a RoboSense capture through the one vendor selector."""
    from soar.data.base import DatasetError
    from soar.data.recording import read_frame
    from soar.data.sequence import open_sequence
    from soar_client.replay import read_recording

    path = _capture(tmp_path / "helios.pcap", "Helios")
    scans = read_recording(path)
    assert len(scans) >= 1 and scans[0].pose is None and len(scans[0].points) > 1000
    np.testing.assert_array_equal(read_frame(path, 0).points, scans[0].points)
    with pytest.raises(DatasetError, match="RoboSense pcap has no poses"):
        open_sequence(path)
    seq = open_sequence(path, need_poses=False)
    assert seq.sensor == {"format": "robosense"} and len(seq.timestamps) == len(scans)


@pytest.mark.parametrize("model", list(LASERS))
def test_far_returns_keep_their_range(tmp_path: Path, model: str) -> None:
    """100 m is 20,000 units of 5 mm: times an integer unit a uint16 would wrap past 65.5 m
    (rs_driver multiplies in float, and so must the reader)."""
    _, scan = next(RoboSenseRecording(_capture(tmp_path / "far.pcap", model, range_m=100.0)).frames())
    np.testing.assert_allclose(np.linalg.norm(scan.points, axis=1), 100.0, atol=0.2)  # the lens offsets: cm
