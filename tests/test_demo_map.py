"""The bundled demo map: it validates, and it localizes the bundled held-out scans as recorded
and consistently with the metrics its manifest claims."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from soar.assets import demo_map_dir, demo_scans_dir, maps_store_dir
from soar.data.sequence import open_sequence
from soar.geometry.gravity import GravityPrior
from soar.mappkg import list_versions, load_newest, open_map
from soar.metrics import rotation_error, translation_error


@pytest.fixture(scope="module")
def demo_map():
    return load_newest(maps_store_dir(), demo_map_dir().name)


def test_demo_map_is_bundled_and_small(demo_map) -> None:
    assert list_versions(maps_store_dir(), "demo"), "no bundled demo map"
    size = sum(p.stat().st_size for p in demo_map.path.iterdir())
    scans = sum(p.stat().st_size for p in demo_scans_dir().rglob("*") if p.is_file())
    assert size + scans <= 10 * 1024 * 1024
    for key in ("sr", "recall_5m", "frames"):
        assert key in demo_map.metrics, f"manifest metrics lack {key}"
    assert demo_map.manifest["training"]["sequences"], "the manifest names its training flights"


def test_bundled_scans_localize_as_recorded(demo_map) -> None:
    expected = json.loads((demo_scans_dir() / "expected.json").read_text())
    assert expected["map_version"] == demo_map.version
    seq = open_sequence(demo_scans_dir())
    assert len(seq) == len(expected["scans"]) >= 4
    successes = []
    for i, want in enumerate(expected["scans"]):
        frame = seq[i]
        res = demo_map.localize(
            frame.points, gravity=GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg)
        )
        assert res.gravity_source == want["gravity_source"] == "request"
        t = float(translation_error(frame.pose, res.pose))
        r = float(rotation_error(frame.pose, res.pose))
        assert res.success == want["solved"]
        # Seeded RANSAC on the same predictions gives the same pose; allow float noise only.
        assert t == pytest.approx(want["t_err_m"], abs=0.05, rel=0.02)
        assert r == pytest.approx(want["r_err_deg"], abs=0.05, rel=0.02)
        assert 0.0 <= res.confidence <= 1.0
        successes.append(t <= 5.0 and r <= 5.0)
    # The bundled scans are a sample of the test flights the manifest's SR was measured on:
    # their success rate must fall within a 3-sigma binomial band of it.
    n, sr = len(successes), demo_map.metrics["sr"]
    band = 3.0 * math.sqrt(max(sr * (1.0 - sr), 1.0 / n) / n) + 1.0 / n
    assert abs(float(np.mean(successes)) - sr) <= band


def test_demo_map_localizes_its_scans(demo_map) -> None:
    """The bundled map is accurate: every bundled scan within 0.5 m / 0.5 deg with the IMU's gravity,
    and within 5 m / 5 deg with gravity estimated from the scan alone."""
    assert demo_map.method == "cells"
    seq = open_sequence(demo_scans_dir())
    assert seq.gravity is not None, "the bundled scans carry their IMU gravity (imu.txt)"
    for i in range(len(seq)):
        frame = seq[i]
        prior = GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg)
        res = demo_map.localize(frame.points, gravity=prior)
        assert res.success
        assert translation_error(frame.pose, res.pose) < 0.5
        assert rotation_error(frame.pose, res.pose) < 0.5
        assert res.confidence > 0.5
        own = demo_map.localize(frame.points)
        assert own.gravity_source == "scan"
        assert own.success and translation_error(frame.pose, own.pose) < 5.0
        assert rotation_error(frame.pose, own.pose) < 5.0


def test_a_stray_return_at_1e20_m_is_dropped_not_fatal() -> None:
    """One garbage return far beyond the sensor's range leaves the answer as it was."""
    model = open_map(demo_map_dir())
    frame = open_sequence(demo_scans_dir())[0]
    prior = GravityPrior(tuple(frame.gravity), 0.3)
    clean = model.localize(frame.points, gravity=prior)
    dirty = np.vstack([frame.points, [[1e20, 0.0, 0.0]]]).astype(np.float32)
    res = model.localize(dirty, gravity=prior)
    assert res.success and translation_error(clean.pose, res.pose) < 1e-6


def test_the_voxelizer_refuses_coordinates_it_cannot_grid() -> None:
    from soar_client.voxels import voxel_means

    with pytest.raises(ValueError, match="too far out"):
        voxel_means(np.array([[0.0, 0.0, 0.0], [1e20, 0.0, 0.0]]), 2.0)
    means, counts, _ = voxel_means(np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [5.0, 0.0, 0.0]]), 1.0)
    assert counts.tolist() == [2, 1] and np.allclose(means[0], [0.2, 0.2, 0.2])


def test_the_deadline_is_checked_between_stages(monkeypatch) -> None:
    """A deadline that passes during inference stops the request before the solver runs."""
    from soar import pipeline as pipeline_module
    from soar.pipeline import DeadlineExceeded

    model = open_map(demo_map_dir())
    frame = open_sequence(demo_scans_dir())[0]
    pipeline = model.pipeline
    clock = {"now": 0.0}  # a fake monotonic clock: inference "takes" ten seconds
    monkeypatch.setattr(pipeline_module.time, "monotonic", lambda: clock["now"])
    predict = pipeline.predict

    def predict_for_ten_seconds(desc):
        clock["now"] += 10.0
        return predict(desc)

    monkeypatch.setattr(pipeline, "predict", predict_for_ten_seconds)
    prior = GravityPrior(tuple(frame.gravity), 0.3)
    with pytest.raises(DeadlineExceeded, match="before pose solving"):
        pipeline.localize(frame.points, prior, deadline=5.0)
    clock["now"] = 0.0
    assert pipeline.localize(frame.points, prior, deadline=50.0).result.success


def test_a_pose_prior_is_tracked_by_registration_and_a_flipped_heading_is_not_tracking() -> None:
    """The bundled map's build calibrated its tracking: a prior 2 m and 2 degrees off registers the
    scan to the surface (no anchors described); the same prior with its heading 180 degrees off
    is no tracking answer (the heading check) and the global search answers, right."""
    import math

    from soar.pose.tracking import PosePrior

    model = open_map(demo_map_dir())
    frame = open_sequence(demo_scans_dir())[1]
    gravity = GravityPrior(tuple(frame.gravity), 0.3)
    heading = math.degrees(math.atan2(frame.pose[1, 0], frame.pose[0, 0]))
    near = PosePrior(tuple(frame.pose[:3, 3] + [2.0, 1.0, 0.0]), 5.0, heading + 2.0, 5.0)
    loc = model.localize(frame.points, gravity=gravity, pose_prior=near)
    assert loc.mode == "tracking" and loc.status == "localized" and loc.stats["anchors"] == 0
    assert translation_error(frame.pose, loc.pose) < 0.1
    flipped = PosePrior(near.position, 5.0, heading + 180.0, 5.0)
    loc = model.localize(frame.points, gravity=gravity, pose_prior=flipped)
    assert loc.mode == "global" and loc.stats["anchors"] > 0 and loc.status == "localized"
    assert translation_error(frame.pose, loc.pose) < 0.1
