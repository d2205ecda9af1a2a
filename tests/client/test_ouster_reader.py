"""The Ouster reader on the vendored real recordings (needs the ouster extra), and that
the light client does not import the heavy readers until a recording is opened."""

from __future__ import annotations

import json
import subprocess
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from soar_client import codec
from soar_client.codec_bits import CodecError
from soar_client.sensor_image import SensorCache, SensorIntrinsics

DATA = Path(__file__).resolve().parents[1] / "data" / "ouster"
PCAPS = ["OS-1-128_v2.3.0_1024x10_lb_n1", "OS-0-128-U1_v2.3.0_1024x10", "OS-2-128-U1_v2.3.0_1024x10"]


def test_readers_import_their_libraries_only_when_opened() -> None:
    code = (
        "import sys\n"
        "import soar_client.ouster, soar_client.rosbag\n"
        "bad = [m for m in ('ouster.sdk', 'mcap', 'mcap_ros2', 'rosbags') if m in sys.modules]\n"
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


# ---- defects found with ouster-sdk's own test recordings ---------------------------------
# The reader's own logic (dropping incomplete frames, saying why none came, the second
# return) runs on a stand-in for the few ouster-sdk calls it makes, so CI without the SDK
# tests it too; the test_sdk_* ones check the same on real recordings where the SDK is.

META = DATA / "metadata"  # firmware 1.12-1.14 files from ouster-sdk's tests/metadata
OS1_JSON = DATA / "OS-1-128_v2.3.0_1024x10.json"
LEGACY = [
    "1_12_os1-991913000010-64",
    "1_12_os1-991937000062-64_legacy",
    "1_14_beta_os1-991937000062-16A0_legacy",
]


class _Source(list):
    """The fake SDK's frame or packet source: its items, ``sensor_info`` and ``close()``."""

    sensor_info: list

    def close(self) -> None:
        pass


def _fake_sdk(monkeypatch, frames, sizes=(48, 24832), osf_errors=()) -> None:
    """ouster-sdk as far as the reader calls it: an OS1-128 (24,832-byte lidar packets) whose
    source gives ``frames``, a pcap whose UDP payloads are ``sizes`` bytes, an OSF reader that
    reports ``osf_errors``."""
    text = OS1_JSON.read_text()
    meta = json.loads(text)  # its SensorInfo: the metadata, read as the SDK gives it
    fmt = SimpleNamespace(**meta["data_format"])
    b2l = np.eye(4)
    b2l[0, 3] = meta["lidar_origin_to_beam_origin_mm"]
    info = SimpleNamespace(
        format=fmt,
        to_json_string=lambda: text,
        beam_altitude_angles=meta["beam_altitude_angles"],
        beam_azimuth_angles=meta["beam_azimuth_angles"],
        beam_to_lidar_transform=b2l,
        lidar_to_sensor_transform=np.reshape(meta["lidar_to_sensor_transform"], (4, 4)),
    )
    info.imu_to_sensor_transform = np.eye(4)

    def source(items, **_):
        out = _Source(items)
        out.sensor_info = [info]
        return out

    class Reader:
        def __init__(self, path, handler) -> None:
            self.handler = handler

        def messages(self):
            for e in osf_errors:
                self.handler("warning", e)
            return iter(())

    stream = SimpleNamespace(payload_size_counts=dict.fromkeys(sizes, 1))
    sdk = types.ModuleType("ouster.sdk")
    sdk.open_source = lambda path, **kw: source(frames)
    sdk.open_packet_source = lambda path, **kw: source([])
    sdk.core = SimpleNamespace(
        destagger=lambda info, a: np.asarray(a),
        ImuPacket=type("ImuPacket", (), {}),
        PacketFormat=lambda info: SimpleNamespace(lidar_packet_size=24832),
    )
    sdk.osf = SimpleNamespace(Reader=Reader)
    sdk.pcap = SimpleNamespace(_packet_info_stream=lambda path, n: SimpleNamespace(udp_streams={"l": stream}))
    top = types.ModuleType("ouster")
    top.sdk = sdk
    monkeypatch.setitem(sys.modules, "ouster", top)
    monkeypatch.setitem(sys.modules, "ouster.sdk", sdk)


def _fake_frame(complete: bool = True, second: bool = False) -> SimpleNamespace:
    rng = np.zeros((128, 1024), np.uint32)
    rng[::3, ::5] = 7000  # millimetres
    fields = {"RANGE": rng, "REFLECTIVITY": np.full_like(rng, 9)}
    if second:  # a dual-return profile: a farther second return in some cells
        fields["RANGE2"] = np.where((rng > 0) & (np.arange(1024) % 2 == 0), 12_000, 0).astype(np.uint32)
    ts = 10**12 + np.arange(1024, dtype=np.uint64) * 97_656  # ns
    return SimpleNamespace(
        complete=lambda window: complete,
        has_field=fields.__contains__,
        field=fields.__getitem__,
        timestamp=ts,
    )


def _recording(tmp_path: Path, suffix: str = ".pcap") -> Path:
    (tmp_path / "rec.json").write_text(OS1_JSON.read_text())
    path = tmp_path / f"rec{suffix}"
    path.write_bytes(b"")
    return path


def test_incomplete_frames_are_dropped_warned_of_and_counted(tmp_path: Path, monkeypatch) -> None:
    """A frame missing columns (truncated or damaged file, lost packets) never passes as a
    normal one: it is dropped with a warning, counted, and the others keep their index."""
    from soar_client.ouster import OusterRecording, RecordingError

    pcap = _recording(tmp_path)
    _fake_sdk(monkeypatch, [_fake_frame(), _fake_frame(complete=False), _fake_frame()])
    rec = OusterRecording(pcap)
    with pytest.warns(UserWarning, match="1 of 3 frames dropped, incomplete: columns missing"):
        frames = list(rec.frames())
    assert [f.index for f in frames] == [0, 2] and rec.dropped == 1
    with pytest.raises(RecordingError, match="no frame 1"), pytest.warns(UserWarning, match="1 of 3"):
        rec.frame(1)
    _fake_sdk(monkeypatch, [_fake_frame(complete=False)])
    with pytest.raises(RecordingError, match="no complete frame, 1 incomplete"):
        list(OusterRecording(pcap).frames())


@pytest.mark.parametrize(
    ("fake", "message"),
    [
        ({"sizes": (48, 8448)}, r"do not fit .*24832 bytes a packet, the file's: \[48, 8448\].*--metadata"),
        ({"sizes": (48, 24832)}, "do not fit .*another sensor's serial number"),
        ({"sizes": ()}, "truncated: not one whole packet in its 0 bytes"),
    ],
)
def test_no_frame_from_a_pcap_is_an_error_that_says_why(tmp_path: Path, monkeypatch, fake, message) -> None:
    from soar_client.ouster import OusterRecording, RecordingError

    _fake_sdk(monkeypatch, [], **fake)
    with pytest.raises(RecordingError, match=message):
        OusterRecording(_recording(tmp_path)).frame(0)


def test_no_frame_from_an_osf_says_corrupt_or_empty(tmp_path: Path, monkeypatch) -> None:
    from soar_client.ouster import OusterRecording, RecordingError

    osf = _recording(tmp_path, ".osf")
    _fake_sdk(monkeypatch, [], osf_errors=["Invalid chunk at file offset 0"])
    with pytest.raises(RecordingError, match=r"corrupt OSF, a chunk's CRC is bad \(Invalid chunk"):
        list(OusterRecording(osf).frames())
    _fake_sdk(monkeypatch, [])
    with pytest.raises(RecordingError, match=r"rec\.osf: no frame"):
        list(OusterRecording(osf).frames())


def test_dual_return_profiles_give_the_second_return_as_extra_points(tmp_path: Path, monkeypatch) -> None:
    from soar_client.ouster import OusterRecording

    _fake_sdk(monkeypatch, [_fake_frame(second=True)])
    f = next(OusterRecording(_recording(tmp_path)).frames())
    assert f.ranges2 is not None
    first, second = f.ranges > 0, f.ranges2 > 0
    n = int(first.sum())
    assert second.sum() > 0 and len(f.points()) == len(f.point_times()) == n + second.sum()
    want = f.intrinsics.points(f.ranges2[second], np.flatnonzero(second))
    np.testing.assert_allclose(f.points()[n:], want, atol=1e-5)
    np.testing.assert_array_equal(
        f.point_times()[n:], f.column_times[f.intrinsics.measurement_columns()[second]]
    )
    assert np.abs(np.linalg.norm(f.points()[n:], axis=1) - 12.0).max() < 0.1  # the farther return
    assert f.organized_points().shape == (128, 1024, 3)  # the range image stays the first return


def test_sizes_are_checked_before_anything_is_read(tmp_path: Path) -> None:
    from soar_client.ouster import OusterRecording, RecordingError

    pcap = tmp_path / "big.pcap"
    pcap.write_bytes(b"")
    with (tmp_path / "big.json").open("wb") as fh:
        fh.truncate((16 << 20) + 1)  # sparse: nothing written
    with pytest.raises(RecordingError, match="over 16 MiB, not sensor metadata"):
        OusterRecording(pcap)
    meta = json.loads(OS1_JSON.read_text())
    meta["data_format"]["columns_per_frame"] = 1_000_000  # an SDK would allocate GBs a frame
    with pytest.raises(CodecError, match="a 128 x 1000000 frame"):
        SensorIntrinsics.from_ouster(meta)


@pytest.mark.parametrize("name", LEGACY)
def test_firmware_1_12_to_1_14_metadata_gives_the_sdks_points(name: str) -> None:
    """1.12 (nested, its data format an error string: defaults from lidar_mode), 1.12 flat (no
    data format), 1.14 flat (no beam origin: the product line's): the SDK's own points
    (sdk_points.npz, made with ouster-sdk 1.0.1 by make_sdk_points.py)."""
    ref = np.load(META / "sdk_points.npz")
    intr = SensorIntrinsics.from_ouster(json.loads((META / f"{name}.json").read_text()))
    got = intr.points(ref[f"{name}_range_mm"] / 1000.0, ref[f"{name}_cells"])
    assert np.abs(got - ref[f"{name}_xyz"]).max() < 2e-5


def _flat() -> dict:
    return json.loads(OS1_JSON.read_text())


def _nested(drop: str) -> dict:
    meta = json.loads((DATA / "OS-0-128_v3.0.1_1024x10.json").read_text())
    del meta[drop]
    return meta


def _edit(meta: dict, key: str, value) -> dict:
    meta[key] = value
    return meta


MALFORMED = {  # each refused by ouster-sdk 1.0.1 too, or (frame size) a bound of ours
    "nested without calibration_status": (
        lambda: _nested("calibration_status"),
        "mixes the nested and the flat",
    ),
    "nested without sensor_info": (lambda: _nested("sensor_info"), "lacks sensor_info"),
    "flat with a calibration_status": (lambda: _edit(_flat(), "calibration_status", {}), "mixes the nested"),
    "an altitude angle short": (
        lambda: _edit(_flat(), "beam_altitude_angles", _flat()["beam_altitude_angles"][:-1]),
        "beam_altitude_angles must be 128 numbers",
    ),
    "a numeric string angle": (
        lambda: _edit(_flat(), "beam_azimuth_angles", ["1.5", *_flat()["beam_azimuth_angles"][1:]]),
        "beam_azimuth_angles must be 128 numbers",
    ),
    "a boolean in a transform": (
        lambda: _edit(
            _flat(), "lidar_to_sensor_transform", [True, *_flat()["lidar_to_sensor_transform"][1:]]
        ),
        "lidar_to_sensor_transform must be 16 numbers",
    ),
    "a fractional pixel shift": (
        lambda: _edit(_flat(), "data_format", {**_flat()["data_format"], "pixel_shift_by_row": [1.5] * 128}),
        "pixel_shift_by_row must be",
    ),
    "64 angles for an OS-1-16 (1.13)": (
        lambda: json.loads((META / "1_13_os1-991937000062-16A0_legacy.json").read_text()),
        "beam_altitude_angles must be 16 numbers",
    ),
}


@pytest.mark.parametrize("case", MALFORMED)
def test_malformed_metadata_is_refused(case: str) -> None:
    make, message = MALFORMED[case]
    with pytest.raises(CodecError, match=message):
        SensorIntrinsics.from_ouster(make())


def test_sdk_reads_and_refuses_the_same_metadata() -> None:
    pytest.importorskip("ouster.sdk")
    from ouster.sdk import core

    from soar_client.ouster import intrinsics_of

    for path in sorted(META.glob("*.json")) + sorted(DATA.glob("*.json")):
        text = path.read_text()
        try:
            sdk = intrinsics_of(core.SensorInfo(text))
        except Exception:
            sdk = None
        try:
            ours = SensorIntrinsics.from_ouster(json.loads(text))
        except CodecError:
            ours = None
        assert (sdk is None) == (ours is None), path.name
        assert sdk is None or ours is None or sdk.sensor_id == ours.sensor_id, path.name


def test_sdk_wrong_metadata_cut_pcaps_and_corrupt_osf_are_clear_errors(tmp_path: Path) -> None:
    pytest.importorskip("ouster.sdk")
    from ouster.sdk import open_source, osf

    from soar_client.ouster import OusterRecording, RecordingError

    os2 = DATA / f"{PCAPS[2]}.pcap"  # RNG19_RFL8_SIG16_NIR16: 24,832-byte lidar packets
    with pytest.raises(RecordingError, match=r"do not fit .*8448 bytes a packet, the file's: \[48, 24832\]"):
        OusterRecording(os2, metadata=OS1_JSON).frame(0)  # an OS1-128's RNG15_RFL8_NIR8
    other = json.loads((DATA / f"{PCAPS[2]}.json").read_text())
    other["prod_sn"], other["initialization_id"] = "999999999999", 12345
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(RecordingError, match="another sensor's serial number"):
        OusterRecording(os2, metadata=tmp_path / "other.json").frame(0)
    data = (DATA / f"{PCAPS[0]}.pcap").read_bytes()
    for size, message in (
        (1000, "truncated: not one whole packet in its 1000 bytes"),
        (len(data) // 2, "no complete"),
    ):
        (tmp_path / "cut.pcap").write_bytes(data[:size])
        with pytest.raises(RecordingError, match=message):
            list(OusterRecording(tmp_path / "cut.pcap", metadata=OS1_JSON).frames())
    src = open_source(str(DATA / f"{PCAPS[0]}.pcap"), sensor_idx=0)
    writer = osf.Writer(str(tmp_path / "one.osf"), src.sensor_info[0])
    for frames in src:
        writer.save(0, frames[0])
    writer.close()
    blob = bytearray((tmp_path / "one.osf").read_bytes())
    blob[len(blob) // 2] ^= 0xFF  # inside the frame's chunk: its CRC32 no longer holds
    (tmp_path / "bad.osf").write_bytes(bytes(blob))
    with pytest.raises(RecordingError, match="corrupt OSF, a chunk's CRC is bad"):
        list(OusterRecording(tmp_path / "bad.osf").frames())


def test_sdk_dual_return_frames_give_both_returns(tmp_path: Path) -> None:
    pytest.importorskip("ouster.sdk")
    from ouster.sdk import core, open_source, osf

    from soar_client.ouster import OusterRecording

    meta = json.loads(OS1_JSON.read_text())
    meta["data_format"]["udp_profile_lidar"] = "RNG19_RFL8_SIG16_NIR16_DUAL"
    info = core.SensorInfo(json.dumps(meta))
    real = next(iter(open_source(str(DATA / f"{PCAPS[0]}.pcap"), sensor_idx=0)))[0]
    scan = getattr(core, "LidarFrame", core.LidarScan)(info)
    rng = np.asarray(real.field("RANGE"))
    scan.field("RANGE")[:] = rng
    scan.field("RANGE2")[:] = np.where((rng > 0) & (np.arange(1024) % 7 == 0), rng + 4000, 0)
    scan.status[:], scan.timestamp[:] = real.status, real.timestamp
    writer = osf.Writer(str(tmp_path / "dual.osf"), info)
    writer.save(0, scan)
    writer.close()
    f = next(OusterRecording(tmp_path / "dual.osf").frames())
    want = core.destagger(info, core.XYZLut(info, use_extrinsics=False)(scan.field("RANGE2")))
    assert f.ranges2 is not None
    second = f.ranges2 > 0
    n = int((f.ranges > 0).sum())
    assert second.sum() > 10_000 and len(f.points()) == n + second.sum()
    assert np.abs(f.points()[n:] - want[second]).max() < 5e-5
