"""The status follows the map's confidence threshold; the build's rule for choosing it; deskew
on the in-process route."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from soar.assets import demo_map_dir, demo_scans_dir, maps_store_dir
from soar.data.sequence import open_sequence
from soar.geometry.deskew import SweepMotion
from soar.geometry.gravity import GravityPrior
from soar.mappkg import MANIFEST_FILE, list_versions, load_map
from soar.pose.confidence import DEFAULT_THRESHOLD, THRESHOLD_CEILING, choose_threshold, status_for


def _copy_with_threshold(tmp_path, threshold: float):
    src = maps_store_dir() / demo_map_dir().name
    version = list_versions(maps_store_dir(), src.name)[-1]
    dst = tmp_path / f"v{len(list(tmp_path.iterdir()))}"  # thresholds may print alike
    shutil.copytree(src / version, dst)
    manifest = json.loads((dst / MANIFEST_FILE).read_text())
    manifest["confidence_threshold"] = threshold
    (dst / MANIFEST_FILE).write_text(json.dumps(manifest))
    return load_map(dst)


@pytest.fixture(scope="module")
def frame():
    return open_sequence(demo_scans_dir())[0]


def test_status_follows_the_manifest_threshold(tmp_path, frame) -> None:
    prior = GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg) if frame.gravity is not None else None
    base = _copy_with_threshold(tmp_path, 0.5)
    loc = base.localize(frame.points, gravity=prior)
    assert loc.success and 0.0 < loc.confidence < 1.0
    # A threshold no answer reaches: the first (half-anchor) pass and the full pass both run.
    full = _copy_with_threshold(tmp_path, 1.0).localize(frame.points, gravity=prior)
    assert full.status == "uncertain" and full.stats["anchors"] > loc.stats["anchors"]
    best = max(loc.confidence, full.confidence)
    above = _copy_with_threshold(tmp_path, min(best + 1e-6, 1.0))
    below = _copy_with_threshold(tmp_path, best - 1e-6)
    assert above.confidence_threshold > best > below.confidence_threshold
    assert above.localize(frame.points, gravity=prior).status == "uncertain"
    assert below.localize(frame.points, gravity=prior).status == "localized"
    for model in (base, above, below):
        answer = model.localize(frame.points, gravity=prior)
        assert (answer.status == "localized") == (answer.confidence >= model.confidence_threshold)
    assert status_for(False, 0.99, 0.1) == "failed"


def test_deskew_runs_first_and_is_reported(tmp_path, frame) -> None:
    model = _copy_with_threshold(tmp_path, 0.5)
    prior = GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg) if frame.gravity is not None else None
    plain = model.localize(frame.points, gravity=prior)
    times = np.zeros(len(frame.points))  # all at time 0: deskewing moves nothing
    still = model.localize(frame.points, gravity=prior, times=times, motion=SweepMotion(velocity=(5.0, 0, 0)))
    assert still.deskewed and not plain.deskewed and "deskew_ms" in still.timings
    np.testing.assert_allclose(still.pose, plain.pose, atol=1e-6)
    with pytest.raises(ValueError, match="one per point"):
        model.localize(frame.points, times=np.zeros(3), motion=SweepMotion())


def test_threshold_rule() -> None:
    assert choose_threshold([], []) == DEFAULT_THRESHOLD
    probs = np.linspace(0, 1, 101)
    # Right exactly when the confidence is at least 0.7: the rule picks 0.7.
    assert choose_threshold(probs, probs >= 0.7) == pytest.approx(0.7)
    assert choose_threshold(probs, probs >= 0.2) == pytest.approx(DEFAULT_THRESHOLD)
    assert choose_threshold(probs, np.zeros(101, bool)) == THRESHOLD_CEILING


def test_cross_validated_penalty_is_sharper_on_separable_data() -> None:
    from soar.pose.confidence import Confidence

    rng = np.random.default_rng(0)
    good = [{"num_inliers": rng.uniform(60, 200), "inlier_ratio": rng.uniform(0.3, 0.8)} for _ in range(60)]
    bad = [{"num_inliers": rng.uniform(3, 25), "inlier_ratio": rng.uniform(0.01, 0.08)} for _ in range(60)]
    stats, ok = good + bad, [True] * 60 + [False] * 60
    fixed = Confidence().fit(stats, ok, l2=3.0)
    auto = Confidence().fit_auto(stats, ok)
    assert auto.l2 < 3.0 and auto.cv_log_loss is not None
    assert auto.predict_many(good).mean() > fixed.predict_many(good).mean()
    assert auto.predict_many(bad).mean() < fixed.predict_many(bad).mean()
