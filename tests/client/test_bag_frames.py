"""A ROS 2 bag's frames are its cloud messages in order, whatever their log times."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

rosbag = pytest.importorskip("soar_client.rosbag")
pytest.importorskip("mcap_ros2")


def test_clouds_sharing_one_log_time_are_separate_frames(tmp_path: Path) -> None:
    """Three clouds logged at one time: each frame is its own cloud (the reader found a
    frame by its log time, so frames 1 and 2 were frame 0's cloud)."""
    clouds = [(7.0, np.full((10 * (i + 1), 3), i + 1.0), None) for i in range(3)]
    bag = rosbag.BagRecording(rosbag.write_bag(tmp_path / "same_time.mcap", clouds))
    assert len(bag) == 3
    for i in (0, 1, 2, -1):
        frame = bag.frame(i)
        n = i % 3 + 1
        assert frame.index == i % 3 and frame.scan.points.shape == (10 * n, 3)
        np.testing.assert_array_equal(frame.scan.points, np.full((10 * n, 3), n, np.float32))
    assert [len(f.scan.points) for f in bag.frames()] == [10, 20, 30]
