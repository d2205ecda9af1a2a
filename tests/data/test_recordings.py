"""Recordings as data sets: ROS bags the test writes (3 demo frames, IMU, /tf_static, odometry;
MCAP, ROS 1 .bag, a ROS 2 bag folder) and the vendored Ouster frame; the demo map localizes a
frame read from the bag."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support import bags
from typer.testing import CliRunner

from soar.assets import demo_scans_dir
from soar.data.base import DatasetError
from soar.data.recording import read_frame
from soar.data.sequence import open_scene, open_sequence

rosbag = pytest.importorskip("soar_client.rosbag")
pytest.importorskip("rosbags")

OUSTER = Path(__file__).resolve().parents[1] / "data" / "ouster"


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.deg2rad(deg)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


# LiDAR -> body: mounted 0.1 m forward, 0.05 m down, turned 30 deg about z.
EXTRINSIC = np.eye(4)
EXTRINSIC[:3, :3] = _rotation([0, 0, 1], 30.0)
EXTRINSIC[:3, 3] = [0.1, 0.0, -0.05]


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    demo = open_sequence(demo_scans_dir())
    frames = [demo[i] for i in range(3)]
    inv = np.linalg.inv(EXTRINSIC)
    clouds = [
        (1000.0 + 0.1 * i, f.points, np.linspace(0.0, 0.1, len(f.points))) for i, f in enumerate(frames)
    ]
    body_poses = [f.pose @ inv for f in frames]  # world <- body = (world <- LiDAR)(LiDAR <- body)
    # The IMU (in the body frame) reads each frame's gravity.
    imu = [(s, EXTRINSIC[:3, :3] @ f.gravity) for (s, _, _), f in zip(clouds, frames, strict=True)]
    path = tmp_path_factory.mktemp("bags") / "03.mcap"
    bags.write_bag(path, clouds, lidar_to_body=EXTRINSIC, body_poses=body_poses, imu=imu)
    return path, frames


def test_bag_round_trips_as_a_sequence(bag: tuple[Path, list]) -> None:
    path, frames = bag
    seq = open_sequence(path)
    assert len(seq) == 3 and seq.name == "03"
    rec = seq.bag
    assert rec.lidar_frame == "lidar" and rec.body_frame == "base_link"
    np.testing.assert_allclose(rec.extrinsic, EXTRINSIC, atol=1e-9)
    for i, want in enumerate(frames):
        got = seq[i]
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_allclose(got.pose, want.pose, atol=1e-6)  # odometry x extrinsic
        assert (
            got.gravity is not None
            and np.degrees(np.arccos(np.clip(got.gravity @ want.gravity, -1, 1))) < 0.01
        )
    np.testing.assert_allclose(seq.timestamps, [1000.0, 1000.1, 1000.2], atol=1e-6)
    scan = rec.frame(1).scan
    assert scan.times is not None and abs(float(scan.times.max()) - 0.1) < 1e-6


def test_scene_folder_reads_bags_by_stem(bag: tuple[Path, list]) -> None:
    scene = open_scene(bag[0].parent)
    assert list(scene.sequences) == ["03"]


def test_demo_map_localizes_a_frame_read_from_the_bag(bag: tuple[Path, list]) -> None:
    from soar.cli import build_app

    path, frames = bag
    out = CliRunner().invoke(build_app(), ["localize", str(path), "--frame", "1", "--json"])
    assert out.exit_code == 0, out.output
    res = json.loads(out.output)
    assert res["success"] and res["gravity_source"] == "request"  # the bag's IMU levelled it
    assert np.linalg.norm(np.asarray(res["translation"]) - frames[1].pose[:3, 3]) < 5.0


def test_bad_bags_are_clear_errors(tmp_path: Path, bag: tuple[Path, list]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(DatasetError, match="MCAP"):
        open_sequence(junk)
    with pytest.raises(DatasetError, match="no frame 7"):
        read_frame(bag[0], 7)
    no_odom = bags.write_bag(tmp_path / "bare.mcap", [(5.0, np.ones((10, 3)), None)])
    with pytest.raises(DatasetError, match="no ground-truth poses"):
        open_sequence(no_odom)
    assert read_frame(no_odom).points.shape == (10, 3)  # localizing needs no ground truth


def test_a_bag_of_clouds_alone(tmp_path: Path) -> None:
    """No /tf_static, IMU or poses: the frames still read, in the cloud's own frame."""
    m = bags.Messages()
    clouds = [
        ("/velodyne_points", 3.0 + i, m.cloud(np.full((5, 3), i + 1.0), None, 3.0 + i, "velodyne"))
        for i in range(2)
    ]
    bag = rosbag.BagRecording(bags.write_messages(tmp_path / "clouds.mcap", m.store, clouds))
    assert len(bag) == 2 and bag.lidar_frame == bag.body_frame == "velodyne"
    np.testing.assert_allclose(bag.timestamps, [3.0, 4.0])
    np.testing.assert_array_equal(bag.frame(1).scan.points, np.full((5, 3), 2.0, np.float32))
    assert bag.poses() is None and bag.frame(0).gravity is None
    np.testing.assert_array_equal(bag.extrinsic, np.eye(4))


@pytest.mark.parametrize("name", ["05.bag", "05"])
def test_a_ros1_bag_and_a_ros2_bag_folder_are_sequences(tmp_path: Path, name: str) -> None:
    """ROS 1 .bag and a ROS 2 bag folder (metadata.yaml + .db3) open as sequences and in a
    scene (the folder named by itself); soar localize reads a frame of either."""
    demo = open_sequence(demo_scans_dir())
    frames = [demo[i] for i in range(2)]
    clouds = [(20.0 + i, f.points, None) for i, f in enumerate(frames)]
    bags.write_bag(
        tmp_path / name,
        clouds,
        lidar_to_body=EXTRINSIC,
        body_poses=[f.pose @ np.linalg.inv(EXTRINSIC) for f in frames],
    )
    seq = open_sequence(tmp_path / name)
    assert len(seq) == 2 and seq.name == "05" and seq.sensor["topic"] == "/points"
    np.testing.assert_allclose(seq[1].pose, frames[1].pose, atol=1e-6)
    np.testing.assert_array_equal(seq[1].points, frames[1].points)
    assert list(open_scene(tmp_path).sequences) == ["05"]
    assert read_frame(tmp_path / name, 1).points.shape == frames[1].points.shape


def test_a_bag_of_two_clouds_needs_its_topic(tmp_path: Path) -> None:
    """Two PointCloud2 topics: an error naming them and --topic; the topic given (read_frame's
    topic=, or BAG_TOPIC as `soar data stats --topic` sets it) picks one."""
    from soar.data.recording import BAG_TOPIC

    m = bags.Messages()
    msgs = [(t, 1.0, m.cloud(np.full((n, 3), 1.0), None, 1.0, "lidar")) for t, n in (("/a", 4), ("/b", 6))]
    path = bags.write_messages(tmp_path / "two.mcap", m.store, msgs)
    with pytest.raises(
        DatasetError, match="topics /a \\(1 messages\\), /b \\(1 messages\\); name one \\(--topic"
    ):
        read_frame(path)
    assert read_frame(path, topic="/b").points.shape == (6, 3)
    token = BAG_TOPIC.set("/a")
    try:
        assert read_frame(path).points.shape == (4, 3)
    finally:
        BAG_TOPIC.reset(token)
    # The command line: soar localize says which option, and takes it.
    from typer.testing import CliRunner

    from soar.cli import build_app

    refused = CliRunner().invoke(build_app(), ["localize", str(path)])
    assert refused.exit_code != 0 and "--topic" in refused.output
    taken = CliRunner().invoke(build_app(), ["localize", str(path), "--topic", "/b", "--json"])
    assert "the scan of 6 points" in taken.output, taken.output  # /b's cloud, read (too small to map)


def test_ouster_recording_as_a_sequence() -> None:
    pytest.importorskip("ouster.sdk")
    seq = open_sequence(OUSTER / "OS-1-128_v2.3.0_1024x10_lb_n1.pcap")
    assert len(seq) == 1 and seq.sensor["beams"] == 128
    f = seq[0]
    ref = np.load(OUSTER / "os1-128_frame0.npz")
    assert len(f.points) == int((ref["range_mm"] > 0).sum())
    np.testing.assert_allclose(f.pose, np.eye(4), atol=1e-9)  # the sample's first pose
    assert f.gravity is not None and abs(np.linalg.norm(f.gravity) - 1) < 1e-9  # from its IMU packets
    one = read_frame(OUSTER / "OS-0-128-U1_v2.3.0_1024x10.pcap")
    assert one.organized is not None and one.organized.shape == (128, 1024, 3)
    assert one.times is not None and 0.09 < float(one.times.max()) < 0.1  # a 10 Hz sweep


@pytest.mark.slow  # plots and overlap on a scene of four bags: about 5 s
def test_data_stats_reads_a_scene_of_bags(tmp_path: Path) -> None:
    from soar.data.statistics import run_stats

    demo = open_sequence(demo_scans_dir())
    scene = tmp_path / "bags" / "s1"
    scene.mkdir(parents=True)
    for name, idx in {"01": [0, 1], "02": [2, 3], "03": [4, 5], "04": [6, 7]}.items():
        frames = [demo[i] for i in idx]
        clouds = [(10.0 + i, f.points, None) for i, f in enumerate(frames)]
        bags.write_bag(scene / f"{name}.mcap", clouds, body_poses=[f.pose for f in frames])
    (scene / "scene.json").write_text(
        json.dumps({"sequences": {"train": ["01", "02"], "test": ["03", "04"]}})
    )
    out = run_stats(tmp_path / "bags", [], tmp_path / "stats")
    assert out["all"]["frames"] == 4 and (tmp_path / "stats" / "stats.json").is_file()


def test_a_bag_of_two_odometry_topics_needs_its_pose_topic(tmp_path: Path) -> None:
    """Two nav_msgs/Odometry topics (a SLAM's and the wheels'): a sequence that needs poses names
    them and --pose-topic rather than take the first; the topic given (BAG_POSE_TOPIC, as `soar
    map build --pose-topic` sets it) gives its poses; a frame alone needs none."""
    from soar.data.recording import BAG_POSE_TOPIC

    m = bags.Messages()
    shifted = np.eye(4)
    shifted[0, 3] = 1.0
    msgs = [("/points", 1.0, m.cloud(np.full((4, 3), 1.0), None, 1.0, "base_link"))]
    msgs += [(t, 1.0, m.odometry(1.0, "base_link", p)) for t, p in (("/odom", np.eye(4)), ("/slam", shifted))]
    path = bags.write_messages(tmp_path / "two.mcap", m.store, msgs)
    with pytest.raises(
        DatasetError, match="pose topics /odom, /slam; name one \\(--pose-topic of soar map build\\)"
    ):
        open_sequence(path)
    assert read_frame(path).points.shape == (4, 3)
    token = BAG_POSE_TOPIC.set("/slam")
    try:
        np.testing.assert_allclose(open_sequence(path).poses[0], shifted, atol=1e-9)
    finally:
        BAG_POSE_TOPIC.reset(token)
    # The command line: soar map build says which option, and takes it (one frame then leaves
    # the test empty: past the topic).
    from soar.cli import build_app

    args = ["map", "build", "--recording", str(path), "--out", str(tmp_path / "store" / "m")]
    refused = CliRunner().invoke(build_app(), [*args, "--work", str(tmp_path / "w")])
    assert refused.exit_code == 2 and "--pose-topic" in refused.output
    taken = CliRunner().invoke(build_app(), [*args, "--work", str(tmp_path / "w"), "--pose-topic", "/slam"])
    assert taken.exit_code == 2 and "leaves the map" in taken.output and "pose topics" not in taken.output
