"""The Ouster reader on the vendored real recordings (needs the ouster extra), and that
the light client does not import the heavy readers until a recording is opened."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from soar_client import codec
from soar_client.sensor_image import SensorCache

DATA = Path(__file__).resolve().parents[1] / "data" / "ouster"
PCAPS = ["OS-1-128_v2.3.0_1024x10_lb_n1", "OS-0-128-U1_v2.3.0_1024x10", "OS-2-128-U1_v2.3.0_1024x10"]


def test_readers_import_their_libraries_only_when_opened() -> None:
    code = (
        "import sys\n"
        "import soar_client.ouster, soar_client.rosbag\n"
        "bad = [m for m in ('ouster.sdk', 'mcap', 'mcap_ros2') if m in sys.modules]\n"
        "assert not bad, f'imported {bad}'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("name", PCAPS)
def test_pcap_frames_match_the_sdk_and_round_trip(name: str) -> None:
    pytest.importorskip("ouster.sdk")
    from ouster.sdk import core, open_source

    from soar_client.ouster import OusterRecording

    rec = OusterRecording(DATA / f"{name}.pcap")  # the metadata JSON is found beside it
    frames = list(rec.frames())
    assert len(frames) == 1
    f = frames[0]
    src = open_source(str(DATA / f"{name}.pcap"), meta=[str(rec.metadata)], sensor_idx=0)
    sdk_frame = next(iter(src))[0]
    info = src.sensor_info[0]
    want = core.destagger(info, core.XYZLut(info, use_extrinsics=False)(sdk_frame))
    valid = f.ranges > 0
    assert np.abs(f.organized_points() - want)[valid].max() < 5e-5
    assert f.gravity is not None and len(rec.imu()[0]) > 0  # its IMU packets
    scan = codec.decode_scan(
        codec.encode_sensor_range(f.ranges, f.intrinsics, column_times=f.column_times), sensors=SensorCache()
    )
    assert np.abs(scan.points - want[valid]).max() <= 0.01 + 1e-4
    assert scan.times is not None and np.abs(scan.times - f.point_times()).max() < 1e-6


def test_osf_reads_like_its_pcap(tmp_path: Path) -> None:
    pytest.importorskip("ouster.sdk")
    from ouster.sdk import open_source, osf

    from soar_client.ouster import OusterRecording

    pcap = DATA / f"{PCAPS[0]}.pcap"
    src = open_source(str(pcap), sensor_idx=0)
    writer = osf.Writer(str(tmp_path / "one.osf"), src.sensor_info[0])
    for frames in src:
        writer.save(0, frames[0])
    writer.close()
    a = next(OusterRecording(pcap).frames())
    b = next(OusterRecording(tmp_path / "one.osf").frames())
    np.testing.assert_array_equal(a.ranges, b.ranges)
    assert b.gravity is None  # an OSF written from frames keeps no IMU packets


def test_bad_recordings_are_clear_errors(tmp_path: Path) -> None:
    pytest.importorskip("ouster.sdk")
    from soar_client.ouster import OusterRecording, RecordingError

    with pytest.raises(RecordingError, match="not an Ouster recording"):
        OusterRecording(tmp_path / "missing.pcap")
    lonely = tmp_path / "lonely.pcap"
    lonely.write_bytes((DATA / f"{PCAPS[1]}.pcap").read_bytes())
    with pytest.raises(RecordingError, match="no metadata JSON"):
        OusterRecording(lonely)
    (tmp_path / "lonely.json").write_text("{}")
    with pytest.raises(RecordingError):
        OusterRecording(lonely)
