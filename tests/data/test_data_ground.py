"""Ground platforms of the simulator (`soar data synth --platform ground-car|ground-walk`): an
upright sensor 1.5-2 m over the terrain, on a route over open ground between the buildings."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("open3d")
pytest.importorskip("scipy")

from soar.data.flights import default_plans, fly
from soar.data.lidar import LidarSimulator
from soar.data.scenes import KINDS, build_scene
from soar.data.sensor import preset
from soar.data.sequence import open_sequence
from soar.data.synth import SynthConfig, ground_datum, synth_scene

EXTENT, FRAMES, RATE = 120.0, 40, 5.0  # 8 s at 5 Hz: frame-to-frame chords measure the speed


@pytest.fixture(scope="module")
def town():
    return build_scene("town", 0, EXTENT)


def _vertical_share(sim: LidarSimulator, poses: np.ndarray) -> tuple[float, float]:
    """(share of returns on near-vertical surfaces |n_z| < 0.3, on near-horizontal |n_z| > 0.7)."""
    t, normals = sim.ranges(poses, return_normals=True)
    hit = np.isfinite(t) & (t >= sim.sensor.min_range) & (t <= sim.sensor.max_range)
    nz = np.abs(normals[..., 2][hit])
    return float(np.mean(nz < 0.3)), float(np.mean(nz > 0.7))


@pytest.mark.parametrize(
    ("platform", "speeds", "max_tilt"), [("ground-car", (5.0, 10.0), 3.0), ("ground-walk", (1.0, 1.5), 6.0)]
)
def test_ground_run_on_open_ground(town, tmp_path: Path, platform: str, speeds, max_tilt: float) -> None:
    cfg = SynthConfig(("town",), seed=0, extent=EXTENT, frames=FRAMES, rate_hz=RATE, platform=platform)
    synth_scene("town", tmp_path, cfg, sequences=("01",))
    seq = open_sequence(tmp_path / "town" / "01")
    assert seq.sensor["mount_tilt_deg"] == 0.0 and seq.sensor["plan"]["route"] == "street"
    pos = seq.poses[:, :3, 3]
    height = pos[:, 2] - town.ground_height(pos[:, :2])
    assert height.min() >= 1.4 and height.max() <= 2.1
    free = LidarSimulator(town.vertices, town.faces, preset("os1-32-512")).distance_to_surface(pos)
    assert free.min() > 0.3  # never inside (or touching) a building, tree, car or pole
    speed = np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1) * RATE  # over the ground
    assert speeds[0] <= speed.min() and speed.max() <= speeds[1]
    up = np.degrees(np.arccos(np.clip(-seq.gravity[:, 2], -1, 1)))  # the IMU's gravity vs -z
    assert up.max() < max_tilt
    if platform == "ground-walk":
        assert up.max() > 1.0 and np.ptp(height) > 0.03  # sway and gait bob
    assert min(len(seq[i].points) for i in range(0, FRAMES, 8)) > 1000


def test_ground_scans_see_walls_more_than_a_uav(town) -> None:
    from soar.data.flights import FlightPlan
    from soar.data.synth import ground_run

    cfg = SynthConfig(("town",), seed=0, extent=EXTENT, frames=FRAMES, rate_hz=RATE, platform="ground-car")
    upright = preset("os1-32-512", mount_tilt_deg=0.0, mount_offset=(0.0, 0.0, 0.0))
    sim = LidarSimulator(town.vertices, town.faces, upright)
    plan = FlightPlan("street", 0.0, 0.0, 0.0, 1.8, 1.8, 7.5)
    body, _ = ground_run(town, sim, plan, cfg, np.random.default_rng(2))
    uav = preset("os1-32-512")
    uav_plan = default_plans(np.random.default_rng(1), EXTENT)["01"]
    flight, _ = fly(uav_plan, np.random.default_rng(2), EXTENT / 2, ground_datum(town), FRAMES, RATE)
    walls, ground = _vertical_share(sim, body)
    assert np.isinf(sim.ranges(body)).any(axis=1).all()  # some rays reach the sky: not in a hall
    uav_walls, _ = _vertical_share(
        LidarSimulator(town.vertices, town.faces, uav), flight @ uav.mount_transform
    )
    assert walls > 2 * uav_walls and walls + ground > 0.8, (walls, ground, uav_walls)


# sha256 of town/01's poses.txt, imu.txt and sensor.json of the tiny default run below, as the
# UAV code wrote them before the ground platforms came (pure numpy: no ray casting involved).
UAV_DIGEST = {
    "poses.txt": "8dd9d8e5d8d96d411536c1b11d881125264224bcae70439469bc73802dbc37c8",
    "imu.txt": "790b9c4a72979a385983a3a35e53e41eed65580ff6407587aa6aae6177e26517",
    "sensor.json": "d9392f35c37b31a5b88bc0887c6a16d58f8f9bfbf73baa84043f3e055f00f508",
}


def test_default_uav_output_unchanged(tmp_path: Path) -> None:
    synth_scene(
        "town", tmp_path, SynthConfig(scenes=("town",), seed=3, extent=80.0, frames=4), sequences=("01",)
    )
    for name, digest in UAV_DIGEST.items():
        assert hashlib.sha256((tmp_path / "town" / "01" / name).read_bytes()).hexdigest() == digest, name
    assert "platform" not in (tmp_path / "town" / "scene.json").read_text()


def test_ground_cli_and_bad_platform(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from soar.cli import build_app

    args = ["data", "synth", "--out", str(tmp_path), "--scenes", "lab", "--extent", "60", "--frames", "3",
            "--sequences", "01,03", "--platform", "ground-walk"]  # fmt: skip
    res = CliRunner().invoke(build_app(), args)
    assert res.exit_code == 0, res.output
    assert '"platform": "ground-walk"' in (tmp_path / "lab" / "scene.json").read_text()
    assert len(open_sequence(tmp_path / "lab" / "03")) == 3
    bad = CliRunner().invoke(build_app(), [*args[:-1], "ground-boat"])
    assert bad.exit_code != 0 and "platform" in bad.output
    from soar.data.realism import preset as realism

    with pytest.raises(ValueError, match="plain"):
        SynthConfig(KINDS, platform="ground-car", realism=realism("plain", motion="mild"))
