"""Tracking near a pose prior: the candidates it allows, the solve it seeds, and the global
fallback, on generated correspondences and on the bundled demo map's scans."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from soar.pose.ransac4 import Ransac4Params, solve_pose_4dof, yaw_matrix
from soar.pose.tracking import PosePrior, TrackingParams, accept, near_prior, restrict

ASSETS = Path(__file__).resolve().parents[2] / "model" / "soar" / "assets"


def _scene(seed: int = 0, m: int = 300):
    """Levelled anchors, the true pose, and head-like candidates: the true world point (for 60 %
    of the anchors, noise for the rest), and a decoy 400 m away for every anchor (a repeated
    structure the head scores higher), which a global search prefers."""
    rng = np.random.default_rng(seed)
    anchors = np.column_stack([rng.uniform(-50, 50, (m, 2)), rng.uniform(-45, -20, m)])
    yaw, t = math.radians(35.0), np.array([120.0, -40.0, 60.0])
    world = anchors @ yaw_matrix(np.array(yaw)).T + t
    decoy = world + np.array([400.0, 0.0, 0.0]) + rng.normal(0, 0.2, (m, 3))
    noise = rng.uniform(-500, 500, (m, 3))
    true = world + rng.normal(0, 0.2, (m, 3))
    lost = rng.random(m) < 0.4
    true[lost] = rng.uniform(-500, 500, (int(lost.sum()), 3))
    cand = np.stack([true, decoy, noise], axis=1)  # (M, 3, 3)
    prob = np.tile([0.3, 0.6, 0.1], (m, 1))
    return anchors, cand, prob, t, yaw


def test_pose_prior_checks_its_values() -> None:
    with pytest.raises(ValueError, match="sigma_m"):
        PosePrior((0.0, 0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="finite"):
        PosePrior((math.nan, 0.0, 0.0), 5.0)
    with pytest.raises(ValueError, match="yaw_sigma_deg"):
        PosePrior((0.0, 0.0, 0.0), 5.0, 10.0, 0.0)
    assert PosePrior((1, 2, 3), 5.0).widened(10.0).sigma_m == pytest.approx(15.0)


def test_prior_keeps_the_true_candidates_and_drops_the_decoy() -> None:
    anchors, cand, _, t, yaw = _scene()
    prior = PosePrior(tuple(t + np.array([20.0, -15.0, 3.0])), 15.0)
    mask = near_prior(anchors, cand, prior)
    assert mask[:, 0].mean() > 0.55 and not mask[:, 1].any()
    # A heading prior narrows the region: fewer noise candidates pass, the true ones stay.
    with_yaw = near_prior(anchors, cand, PosePrior(prior.position, 15.0, math.degrees(yaw), 5.0))
    assert with_yaw[:, 0].mean() > 0.55 and with_yaw[:, 2].sum() <= mask[:, 2].sum()


def test_prior_30_m_off_solves_near_it_and_300_m_off_gives_up() -> None:
    anchors, cand, prob, t, _ = _scene(seed=1)
    params = Ransac4Params()
    # The global solve takes the decoy, which the head scores higher.
    free = solve_pose_4dof(anchors, cand, prob, params, seed=0)
    assert free.success and np.linalg.norm(free.pose[:3, 3] - t) > 300
    prior = PosePrior(tuple(t + np.array([30.0 / math.sqrt(2), 30.0 / math.sqrt(2), 0.0])), 15.0)
    weights = restrict(anchors, cand, prob, prior)
    assert weights is not None
    near = solve_pose_4dof(anchors, cand, weights, params, seed=0)
    assert near.success and np.linalg.norm(near.pose[:3, 3] - t) < 0.5
    assert accept(near.pose[:3, 3], prior)
    assert near.num_correspondences == len(anchors)  # every anchor still scored
    # 300 m off: too few candidates there, or a solve the prior does not allow: no tracking
    # answer (the pipeline then searches the whole map).
    far = PosePrior(tuple(t + np.array([0.0, 300.0, 0.0])), 15.0)
    assert not accept(near.pose[:3, 3], far)
    for params in (TrackingParams(), TrackingParams(min_anchors=2)):
        w = restrict(anchors, cand, prob, far, params)
        if w is not None:
            res = solve_pose_4dof(anchors, cand, w, Ransac4Params(), seed=0)
            assert not (res.success and accept(res.pose[:3, 3], far))
    assert restrict(anchors, cand, prob, PosePrior(far.position, 1e4)) is None  # too loose to help


@pytest.fixture(scope="module")
def demo():
    from soar.data.native import NativeSequence
    from soar.mappkg import open_map

    return open_map(ASSETS / "maps" / "demo"), NativeSequence(ASSETS / "demo_scans")


@pytest.mark.slow
@pytest.mark.parametrize("index", [0, 5])
def test_demo_scan_tracks_30_m_off_and_falls_back_300_m_off(demo, index: int) -> None:
    from soar.geometry.gravity import GravityPrior

    model, seq = demo
    frame = seq[index]
    gravity = GravityPrior(tuple(frame.gravity), 0.3)
    truth = frame.pose[:3, 3]
    near = model.localize(
        frame.points, gravity=gravity, pose_prior=PosePrior(tuple(truth + np.array([0, 30, 0])), 15.0)
    )
    assert near.mode == "tracking" and near.status == "localized"
    assert np.linalg.norm(near.pose[:3, 3] - truth) < 0.5
    far = model.localize(
        frame.points, gravity=gravity, pose_prior=PosePrior(tuple(truth + np.array([300, 0, 0])), 15.0)
    )
    assert far.mode == "global" and far.status == "localized"
    assert np.linalg.norm(far.pose[:3, 3] - truth) < 0.5
    assert model.localize(frame.points, gravity=gravity).mode == "global"
