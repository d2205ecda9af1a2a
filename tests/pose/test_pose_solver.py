"""The own RANSAC solver: known transforms with outliers, degenerate input, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from test_pose_synth import make_correspondences, pose_errors

from soar.pose import PoseResult, RansacParams, iterations_needed, solve_pose


def test_recovers_known_pose_with_60_percent_outliers() -> None:
    src, dst, pose, inlier = make_correspondences(m=500, outliers=0.6, noise=0.01, seed=1)
    res = solve_pose(src, dst)
    assert res.success, res.reason
    t_err, r_err = pose_errors(pose, res.pose)
    assert t_err < 0.01 and r_err < 0.05
    # The inlier mask is the true inliers (outliers land inside 0.6 m only by rare chance).
    assert res.inlier_mask[inlier].all()
    assert res.inlier_mask[~inlier].sum() <= 3
    assert res.num_inliers == res.inlier_mask.sum() and res.num_correspondences == 500
    assert res.inlier_ratio == pytest.approx(res.num_inliers / 500)


def test_noisy_scene_coordinates_high_outlier_rate() -> None:
    # Network-like: 0.3 m noise, 70 % outliers, a pose far from the origin.
    src, dst, pose, _ = make_correspondences(m=2000, outliers=0.7, noise=0.3, seed=2, offset=3000.0)
    res = solve_pose(src, dst)
    assert res.success
    t_err, r_err = pose_errors(pose, res.pose)
    assert t_err < 0.2 and r_err < 0.2


def test_large_world_coordinates_stay_exact() -> None:
    # A UTM-like offset: float32 would quantise it to 0.5 m; the solver must keep float64.
    src, dst, pose, _ = make_correspondences(m=400, outliers=0.5, noise=0.0, seed=3)
    shift = np.array([5.7e6, 4.1e5, 300.0])
    dst = dst + shift
    pose = pose.copy()
    pose[:3, 3] += shift
    res = solve_pose(src, dst)
    t_err, r_err = pose_errors(pose, res.pose)
    assert res.success and t_err < 1e-6 and r_err < 1e-4  # errors of a noise-free fit: rounding only


def test_stats_for_confidence() -> None:
    src, dst, _, _ = make_correspondences(m=500, outliers=0.5, noise=0.05, seed=4)
    st = solve_pose(src, dst).stats
    keys = ("num_inliers", "inlier_ratio", "residual_mean", "residual_median", "spread_min", "spread_mid")
    keys += ("spread_max", "runner_up_ratio", "iterations", "hypotheses_scored", "off_line_inliers")
    for key in keys:
        assert np.isfinite(st[key]), key
    assert 0 <= st["runner_up_ratio"] < 0.5  # one clear winner on a non-ambiguous scene
    assert st["spread_min"] <= st["spread_mid"] <= st["spread_max"]
    assert 0 < st["residual_median"] < 0.6


def test_runner_up_detects_an_ambiguous_scene() -> None:
    # Half the correspondences agree with one pose, half with another 20 m away: ambiguous.
    src, dst, _, _ = make_correspondences(m=400, outliers=0.0, noise=0.01, seed=5)
    dst[200:] += np.array([20.0, 0.0, 0.0])
    st = solve_pose(src, dst).stats
    assert st["runner_up_ratio"] > 0.8


def test_deterministic_per_seed() -> None:
    src, dst, _, _ = make_correspondences(m=800, outliers=0.7, noise=0.3, seed=6)
    a, b = solve_pose(src, dst, seed=7), solve_pose(src, dst, seed=7)
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.inlier_mask, b.inlier_mask)
    assert a.stats == b.stats


def test_adaptive_stopping_and_cap() -> None:
    src, dst, _, _ = make_correspondences(m=500, outliers=0.2, noise=0.01, seed=8)
    easy = solve_pose(src, dst)
    assert easy.stats["iterations"] <= 512  # far below the cap with 80 % inliers
    capped = solve_pose(src, dst, RansacParams(max_iterations=50))
    assert capped.stats["iterations"] == 50
    assert iterations_needed(0.5, 0.999) == 52
    assert iterations_needed(0.0, 0.999) == float("inf")


def _assert_failure(res: PoseResult, m: int, words: str) -> None:
    assert isinstance(res, PoseResult)
    assert not res.success
    assert np.array_equal(res.pose, np.eye(4))
    assert res.num_inliers == 0 and res.inlier_ratio == 0.0
    assert res.inlier_mask.shape == (m,) and not res.inlier_mask.any()
    assert words in res.reason, res.reason


@pytest.mark.parametrize("m", [0, 1, 2])
def test_fewer_than_three_correspondences(m: int) -> None:
    pts = np.zeros((m, 3))
    words = "no correspondences" if m == 0 else "fewer than 3"
    _assert_failure(solve_pose(pts, pts + 1.0), m, words)


def test_empty_list_input() -> None:
    _assert_failure(solve_pose([], []), 0, "no correspondences")


def test_nan_input() -> None:
    src, dst, _, _ = make_correspondences(m=100, outliers=0.0)
    dst[5, 1] = np.nan
    src[7, 0] = np.inf
    _assert_failure(solve_pose(src, dst), 100, "NaN or infinite")


def test_collinear_points() -> None:
    s = np.linspace(0, 30, 100)[:, None] * np.array([[1.0, 2.0, 0.5]])
    _assert_failure(solve_pose(s, s + 3.0), 100, "no sample passed")


def test_collinear_inliers_among_outliers() -> None:
    # Inliers on a line, outliers random: any non-collinear sample mixes in an outlier.
    rng = np.random.default_rng(9)
    s = np.linspace(0, 30, 60)[:, None] * np.array([[1.0, 0.0, 0.0]])
    line_src, line_dst = s, s + np.array([10.0, 0.0, 0.0])
    o_src, o_dst = rng.uniform(-50, 50, (40, 3)), rng.uniform(-50, 50, (40, 3))
    res = solve_pose(np.vstack([line_src, o_src]), np.vstack([line_dst, o_dst]))
    _assert_failure(res, 100, "collinear")


def test_coincident_points() -> None:
    pts = np.ones((50, 3))
    _assert_failure(solve_pose(pts, pts * 2.0), 50, "no sample passed")


def test_all_outliers() -> None:
    rng = np.random.default_rng(10)
    src, dst = rng.uniform(-50, 50, (300, 3)), rng.uniform(-500, 500, (300, 3))
    res = solve_pose(src, dst, RansacParams(max_iterations=5000))
    assert not res.success and ("too few inliers" in res.reason or "no sample passed" in res.reason)
    assert np.array_equal(res.pose, np.eye(4))


def test_shape_mismatch_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="shape"):
        solve_pose(np.zeros((10, 3)), np.zeros((9, 3)))


def test_params_validation_and_round_trip() -> None:
    p = RansacParams()
    assert (p.inlier_threshold, p.edge_length, p.max_iterations, p.confidence) == (0.6, 0.9, 100_000, 0.999)
    assert RansacParams(**p.to_dict()) == p == RansacParams.from_dict(p.to_dict())
    for bad in ({"inlier_threshold": -1.0}, {"edge_length": 1.5}, {"confidence": 1.0}, {"min_inliers": 2}):
        with pytest.raises(ValueError):
            RansacParams(**bad)
    with pytest.raises(ValueError, match="unknown"):
        RansacParams.from_dict({"threshold": 0.6})
