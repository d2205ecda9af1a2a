"""The Livox reader against Livox's own packet layouts: the packed structs of Livox-SDK (SDK1,
sdk_core/include/livox_def.h, github.com/Livox-SDK/Livox-SDK 9306596a) and Livox-SDK2
(include/livox_lidar_def.h, github.com/Livox-SDK/Livox-SDK2 08f523c9), their headers unchanged, laid over
each UDP payload by tests/support/livox_decode.cpp, which converts to metres and stamps packets as
livox_ros_driver 3d240d56 (lds.h, lds.cpp) and livox_ros_driver2 13eb05e4 (pub_handler.cpp) do; fed the
captures test_livox_reader writes, every data type (Mid-40 cartesian, Avia extended, dual and triple,
Mid-360 high and low, HAP dual echo), an Avia on PPS+GPS stamps and a Mid-360 whose clock jumps, with IMU
packets that vary. Runs where ``LIVOX_SDK_INCLUDE`` lists (colon-separated) the folders holding livox_def.h
and livox_lidar_def.h and g++ is installed:

    LIVOX_SDK_INCLUDE=/path/Livox-SDK/sdk_core/include:/path/Livox-SDK2/include \\
        .venv/bin/pytest -q tests/client/test_livox_sdk_structs.py -s

Proves: every frame's points are the structs' x, y, z (each echo, zero points dropped) in the drivers' metres,
bit for bit, in packet order; each point's time is its packet's timestamp + its firing index x the interval
(SDK2: time_interval x 100 ns / dot_num; SDK1: the model's, 10,000 ns Mid-40/70 or 4,167 Horizon/Tele/Avia, as
lds.h product_type_info_pair_table) from the frame's first, within 1e-6 s; each frame's down is -normalize(the
mean LivoxImuPoint / LivoxLidarImuRawPoint acc of the IMU packets from its first point packet to the next
frame's). Not covered: spherical types (the reader does not read them), the drivers' frame cutting (by
host queue, not sensor time), livox_ros_driver2's host clock for unsynced stamps (the reader keeps the
sensor's) and livox_ros_driver's PPS-only stamps plus receive time. livox_ros_driver2 does not decode the
HAP's DoubleEcho type: its metres here follow CartesianHigh's, a record each dot_num (as Livox-SDK2's
samples/livox_lidar_quick_start/main.cpp loops it), both echoes at the record's time."""

from __future__ import annotations

import math
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from soar_client.livox import LivoxRecording, is_livox_pcap

sys.path.insert(0, str(Path(__file__).parent))
import test_livox_reader as reader_test
from test_livox_reader import CASES, T0

INCLUDE = os.environ.get("LIVOX_SDK_INCLUDE")
pytestmark = pytest.mark.skipif(
    not INCLUDE or not shutil.which("g++"),
    reason="needs LIVOX_SDK_INCLUDE (folders of livox_def.h and livox_lidar_def.h) and g++",
)
REC = np.dtype(
    [
        ("pkt", "<u4"),
        ("sdk", "u1"),
        ("type", "u1"),
        ("echo", "u1"),
        ("ts_type", "u1"),
        ("index", "<u4"),
        ("interval", "<u4"),
        ("ts", "<u8"),
        ("raw", "<i4", 3),
        ("xyz", "<f4", 3),
    ]
)
IMU_TYPES = {1: 6, 2: 0}  # SDK1 kImu, SDK2 kLivoxLidarImuData
# name: the reader test's case, segments, PPS+GPS stamps
RUNS = {case: (case, ((T0, 0.35),), False) for case in CASES}
RUNS["avia-gps"] = ("avia-extended", ((T0, 0.35),), True)
JUMPS = ((T0, 0.25), (T0 - 5_000_000_000, 0.25), (T0 + 3_000_000_000, 0.15))  # test_livox_reader's
RUNS["mid360-jumps"] = ("mid360-high", JUMPS, False)


@pytest.fixture(scope="module")
def livox_decode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    exe = tmp_path_factory.mktemp("livox") / "decode"
    harness = Path(__file__).parents[1] / "support" / "livox_decode.cpp"
    dirs = [f"-I{d}" for d in (INCLUDE or "").split(":") if d]
    subprocess.run(["g++", "-O2", "-std=c++14", "-Wall", *dirs, "-o", str(exe), str(harness)], check=True)
    return exe


def _imu(case: str, ts: int, _orig=reader_test._imu) -> bytes:
    """The reader test's IMU packet with an acceleration that turns with the sensor clock, so that a frame's
    mean depends on which IMU packets it takes."""
    a, b = (ts // 10_000_000 % 50) * 0.01, (ts // 3_000_000 % 7) * 0.02
    acc = (math.sin(a) * math.cos(b), math.sin(b), math.cos(a) * math.cos(b))
    return _orig(case, ts)[:-24] + struct.pack("<6f", 0.01, -0.02, 0.03, *acc)


@pytest.mark.parametrize("run", list(RUNS))
def test_the_reader_gives_the_sdk_structs_points_times_and_gravity(
    tmp_path: Path, livox_decode: Path, monkeypatch: pytest.MonkeyPatch, run: str
) -> None:
    case, segments, gps = RUNS[run]
    sdk, _, _, echoes, model_dt, _, _ = CASES[case]
    monkeypatch.setattr(reader_test, "_imu", _imu)
    pcap, _ = reader_test._capture(tmp_path / "livox.pcap", case, segments, gps=gps)
    assert is_livox_pcap(pcap)
    rec = LivoxRecording(pcap)
    frames = list(rec.frames())
    out = tmp_path / "livox.bin"
    subprocess.run([str(livox_decode), str(pcap), str(out)], env={"TZ": "UTC"}, check=True)
    theirs = np.fromfile(out, REC)
    imu = theirs[theirs["type"] == IMU_TYPES[sdk]]
    pts = theirs[theirs["type"] != IMU_TYPES[sdk]]
    assert len(pts) and np.all(pts["sdk"] == sdk) and np.all(pts["echo"] < echoes)
    assert np.all(pts["ts_type"] == (3 if gps else 0))
    zero = np.all(pts["raw"] == 0, axis=1)
    pts = pts[~zero]  # no return: the reader drops a point whose x, y and z are all 0

    # points: the frames, concatenated, are the structs' points in packet order, the last partial frame cut
    sizes = [len(scan.points) for _, scan in frames]
    ours = np.concatenate([scan.points for _, scan in frames])
    assert 0 < len(ours) < len(pts)
    np.testing.assert_array_equal(ours, pts["xyz"][: len(ours)])

    # times: timestamp + firing index x interval, from the frame's first point
    interval = pts["interval"].astype(np.int64) if sdk == 2 else np.int64(model_dt)
    t_ns = pts["ts"].astype(np.int64) + pts["index"].astype(np.int64) * interval
    starts = np.concatenate([[0], np.cumsum(sizes)])
    t_off = g_off = 0.0
    for k, (stamp, scan) in enumerate(frames):
        a, b = starts[k], starts[k + 1]
        assert a == 0 or pts["pkt"][a] != pts["pkt"][a - 1]  # a frame holds whole packets
        span = pts["ts"][b - 1].astype(np.int64) - pts["ts"][a].astype(np.int64)
        assert 0 <= span < rec.frame_ns  # and its packets' stamps lie within frame_s of its first
        t = (t_ns[a:b] - t_ns[a:b].min()) * 1e-9
        assert scan.times is not None
        t_off = max(t_off, float(np.abs(scan.times - t).max()))

        # gravity: the IMU packets from the frame's first point packet to the next frame's
        lo, hi = pts["pkt"][a], pts["pkt"][b]  # b < len(pts): the partial frame follows the last
        acc = imu["xyz"][(imu["pkt"] >= lo) & (imu["pkt"] < hi)].astype(np.float64)
        down = rec.gravity_at(stamp)
        assert len(acc) and down is not None
        mean = acc.mean(0)
        g_off = max(g_off, float(np.abs(down + mean / np.linalg.norm(mean)).max()))
    assert t_off < 1e-6 and g_off < 1e-6
    print(
        f"{run}: {len(np.unique(theirs['pkt']))} Livox packets ({len(imu)} IMU), {len(frames)} frames, "
        f"{len(ours)} of {len(pts)} points equal ({zero.sum()} zero dropped), "
        f"max time off {t_off * 1e9:.1f} ns, max down off {g_off:.1e}"
    )
