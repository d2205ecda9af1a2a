"""The realism axes of the simulator: world changes, IMU error, sensors, motion during the sweep."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from soar.data.changes import LEVELS, ChangeAmounts, change_world
from soar.data.imu import ImuError, imu_with_error
from soar.data.scenes import build_scene
from soar.data.sensor import preset


@pytest.fixture(scope="module")
def scene():
    return build_scene("town", seed=1, extent=120.0)


def _count(objects, face_object, *tags) -> int:
    """Objects with at least one face, by tag."""
    present = np.unique(face_object)
    return sum(1 for k in present if objects[k][0] in tags)


def test_no_change_is_the_same_world(scene) -> None:
    world = change_world(scene, "none", seed=1)
    assert len(world.faces) == len(scene.faces)
    for tag in ("vehicle", "building", "trunk"):
        assert _count(world.objects, world.face_object, tag) == _count(scene.objects, scene.face_object, tag)


def test_change_generator_adds_and_removes_what_it_says(scene) -> None:
    per = 10.0 / (scene.extent / 100) ** 2  # amounts are per 10 ha: these give about 1x the count
    amounts = ChangeAmounts(
        vehicles_removed=0.5, vehicles_added=40 * per, containers_added=30 * per, trees_felled=0.25,
        trees_added=30 * per, buildings_demolished=3.5 * per, buildings_added=2.5 * per, leaf_off=0.5,
        scaffolds_added=2.5 * per,
    )  # fmt: skip
    world = change_world(scene, amounts, seed=5)
    rep = world.report
    before = {
        t: _count(scene.objects, scene.face_object, t) for t in ("vehicle", "building", "trunk", "crown")
    }
    after = {
        t: _count(world.objects, world.face_object, t) for t in ("vehicle", "building", "trunk", "crown")
    }
    assert rep["vehicles_removed"] == round(0.5 * before["vehicle"])
    assert rep["vehicles_added"] > 0 and rep["containers_added"] > 0
    assert after["vehicle"] == before["vehicle"] - rep["vehicles_removed"] + rep["vehicles_added"]
    assert after["building"] == before["building"] - rep["buildings_demolished"] + rep["buildings_added"]
    assert rep["buildings_demolished"] in (3, 4)
    assert after["trunk"] == before["trunk"] - rep["trees_felled"] + rep["trees_added"]
    assert _count(world.objects, world.face_object, "container") == rep["containers_added"]
    assert _count(world.objects, world.face_object, "porous_crown") == rep["trees_leaf_off"] > 0
    assert _count(world.objects, world.face_object, "scaffold") == rep["scaffolds_added"] in (2, 3)
    # A removed vehicle leaves no face where it stood (nothing else was placed on vehicles).
    removed = [k for k in np.unique(scene.face_object) if scene.objects[k][0] == "vehicle"]
    gone = [k for k in removed if k not in set(np.unique(world.face_object))]
    assert len(gone) == rep["vehicles_removed"]


def test_strong_level_scales_with_area_and_changes_the_ground(scene) -> None:
    world = change_world(scene, "strong", seed=2)
    area = (scene.extent / 100) ** 2 / 10  # in units of 10 ha
    assert world.report["vehicles_added"] + world.report["containers_added"] == pytest.approx(
        (LEVELS["strong"].vehicles_added + LEVELS["strong"].containers_added) * area, rel=0.35
    )
    g_old = scene.vertices[np.unique(scene.faces[scene.face_object == 1])]
    g_new = world.vertices[np.unique(world.faces[world.face_object == 1])]
    assert scene.objects[1][0] == "ground"
    lift = g_new[:, 2] - g_old[:, 2]
    assert lift.min() >= 0.2 and lift.max() <= 0.4  # snow


def test_imu_error_has_the_stated_bias_and_an_honest_or_overconfident_sigma() -> None:
    poses = np.tile(np.eye(4), (50, 1, 1))
    rng = np.random.default_rng(0)
    err = ImuError(bias_deg=3.0, noise_deg=0.0, sigma="overconfident")
    g, sigma, _true = imu_with_error(poses, err, rng)
    angle = np.degrees(np.arccos(np.clip(g @ np.array([0.0, 0.0, -1.0]), -1, 1)))
    np.testing.assert_allclose(angle, 3.0, atol=1e-6)
    np.testing.assert_allclose(sigma, 0.3)
    _, honest, _ = imu_with_error(poses, ImuError(bias_deg=3.0, noise_deg=0.0, sigma="honest"), rng)
    np.testing.assert_allclose(honest, 3.0, atol=1e-9)


def test_rosette_covers_a_circular_field_forward_down_and_never_repeats() -> None:
    s = preset("livox-avia")
    d0, t0 = s.rays(0)
    d1, _ = s.rays(1)
    assert d0.shape == (24_000, 3) and t0.max() < 0.1
    axis = np.array([np.sin(np.radians(150)), 0.0, np.cos(np.radians(150))])  # 30 deg from nadir, forward
    off = np.degrees(np.arccos(np.clip(d0 @ axis, -1, 1)))
    assert off.max() <= 70.4 / 2 + 1e-6 and off.max() > 30
    assert np.abs(d0 - d1).max() > 0.01  # the next frame fills other parts of the field
    s16 = preset("spin-16")
    assert s16.beams == 16 and s16.fov_up_deg == 15.0 and "pattern" not in preset("os1-32-512").to_dict()


@pytest.mark.slow
def test_synth_cli_realism_writes_times_motion_and_a_changed_world(tmp_path: Path) -> None:
    pytest.importorskip("open3d")
    from typer.testing import CliRunner

    from soar.cli import build_app
    from soar.data.sequence import open_sequence

    args = ["data", "synth", "--out", str(tmp_path), "--scenes", "lab", "--extent", "60", "--frames", "3",
            "--sequences", "03", "--motion", "strong", "--changes", "mild", "--imu-bias", "2"]  # fmt: skip
    res = CliRunner().invoke(build_app(), args)
    assert res.exit_code == 0, res.output
    seq = open_sequence(tmp_path / "lab" / "03")
    f = seq[0]
    assert f.times is not None and len(f.times) == len(f.points)
    assert f.times.min() >= 0 and f.times.max() < 0.1  # a 10 Hz sweep
    assert f.motion is not None and np.linalg.norm(f.motion.velocity) > 5
    assert "changes" in seq.sensor and seq.sensor["realism"]["motion"] == "strong"
    bad = CliRunner().invoke(build_app(), [*args[:-2], "--changes", "wild"])
    assert bad.exit_code != 0 and "change level" in bad.output


@pytest.mark.slow
def test_outside_shifts_the_test_flight_off_the_mapped_area(tmp_path: Path) -> None:
    pytest.importorskip("open3d")
    from soar.data.realism import RealismConfig
    from soar.data.sequence import open_sequence
    from soar.data.synth import SynthConfig, synth_scene

    plain = SynthConfig(scenes=("lab",), extent=200.0, frames=3)
    shifted = SynthConfig(scenes=("lab",), extent=200.0, frames=3, realism=RealismConfig(outside=0.25))
    synth_scene("lab", tmp_path / "a", plain, sequences=("03",))
    synth_scene("lab", tmp_path / "b", shifted, sequences=("03",))
    a = open_sequence(tmp_path / "a" / "lab" / "03").poses[:, :2, 3]
    b = open_sequence(tmp_path / "b" / "lab" / "03").poses[:, :2, 3]
    np.testing.assert_allclose(np.linalg.norm(b - a, axis=1), 0.25 * 200.0, atol=1e-6)
    with pytest.raises(ValueError, match="outside"):
        RealismConfig(outside=0.9)


def test_an_unknown_change_level_is_a_clear_error(scene) -> None:
    with pytest.raises(ValueError, match="unknown change level 'wild'"):
        change_world(scene, "wild", seed=1)


def test_a_small_campus_builds() -> None:
    # Roads of the campus grid can fall wholly outside a small extent; they are dropped.
    from soar.data.scenes import build_scene

    assert len(build_scene("campus", extent=150, seed=1).faces) > 0
