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


def test_current_metadata_layout_and_negative_pixel_shifts() -> None:
    """Firmware 3's nested metadata (beam_intrinsics, lidar_data_format, ...), whose pixel
    shifts go negative, gives the SDK's points too."""
    pytest.importorskip("ouster.sdk")
    import json

    from ouster.sdk import core

    from soar_client.ouster import intrinsics_of
    from soar_client.sensor_image import SensorIntrinsics

    text = (DATA / "OS-0-128_v3.0.1_1024x10.json").read_text()
    info = core.SensorInfo(text)
    ours = SensorIntrinsics.from_ouster(json.loads(text))
    assert ours.sensor_id == intrinsics_of(info).sensor_id
    assert ours.pixel_shift is not None and ours.pixel_shift.min() < 0
    rng = np.random.default_rng(0).integers(500, 60_000, (128, 1024)).astype(np.uint32)  # mm
    want = core.destagger(info, core.XYZLut(info, use_extrinsics=False)(rng))
    got = ours.points(core.destagger(info, rng).reshape(-1) / 1000.0).reshape(128, 1024, 3)
    assert np.abs(got - want).max() < 2e-5


def test_replay_reads_an_ouster_recording_with_its_ground_truth() -> None:
    pytest.importorskip("ouster.sdk")
    from soar_client.replay import read_recording

    scans = read_recording(DATA / f"{PCAPS[0]}.pcap")
    assert len(scans) == 1 and scans[0].name == "000000"
    assert scans[0].pose is not None and np.allclose(scans[0].pose, np.eye(4))  # <stem>_poses_kitti.txt
    assert scans[0].gravity is not None and len(scans[0].points) == 107_647
    with pytest.raises(ValueError, match="not a recording"):
        read_recording(DATA / "README.md")
