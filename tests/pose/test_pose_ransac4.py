"""4-DoF RANSAC (yaw + translation) over several candidates per anchor, at UTM-like coordinates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soar.pose.ransac4 import Ransac4Params, fit_4dof, solve_pose_4dof, yaw_matrix

UTM = np.array([5.0e5, 5.7e6, 300.0])


def make_candidates(
    m: int = 400, outliers: float = 0.8, k: int = 3, noise: float = 0.1, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray, np.ndarray]:
    """src (levelled scan), dst (M, K, 3) world candidates, true yaw and t, inlier mask, right slot.

    Every anchor has K candidates; for an inlier anchor exactly one of them (the right slot) is its true
    world position, the others are wrong places nearby; an outlier anchor has only wrong ones.
    """
    rng = np.random.default_rng(seed)
    src = rng.uniform([-50, -50, -70], [50, 50, -40], (m, 3))
    yaw = float(rng.uniform(-np.pi, np.pi))
    t = UTM + rng.uniform(-100, 100, 3)
    true = src @ yaw_matrix(np.array(yaw)).T + t
    dst = true[:, None, :] + rng.uniform(-80, 80, (m, k, 3)) * np.array([1.0, 1.0, 0.3])
    inlier = np.zeros(m, dtype=bool)
    inlier[rng.choice(m, round((1 - outliers) * m), replace=False)] = True
    slot = rng.integers(0, k, m)
    idx = np.flatnonzero(inlier)
    dst[idx, slot[idx]] = true[idx] + rng.normal(0, noise, (len(idx), 3))
    return src, dst, yaw, t, inlier, slot


def _yaw_error_deg(pose: np.ndarray, yaw: float) -> float:
    got = math.atan2(pose[1, 0], pose[0, 0])
    return abs(math.degrees((got - yaw + math.pi) % (2 * math.pi) - math.pi))


@pytest.mark.parametrize("seed", range(4))
def test_recovers_yaw_and_translation_with_80_percent_outliers_and_three_candidates(seed: int) -> None:
    src, dst, yaw, t, inlier, slot = make_candidates(seed=seed)
    res = solve_pose_4dof(src, dst, seed=seed)
    assert res.success, res.stats.get("reason")
    assert res.pose.dtype == np.float64
    np.testing.assert_allclose(res.pose[:3, :3], yaw_matrix(np.array(yaw)), atol=1e-3)
    np.testing.assert_allclose(res.pose[2, :3], [0, 0, 1], atol=1e-12)  # yaw only: z stays z
    assert np.linalg.norm(res.pose[:3, 3] - t) < 0.1  # metres, at x 5e5 / y 5.7e6
    assert _yaw_error_deg(res.pose, yaw) < 0.05
    # The right anchors, each with its right candidate.
    assert np.array_equal(res.inlier_mask, inlier)
    assert res.chosen is not None and np.array_equal(res.chosen[inlier], slot[inlier])
    assert res.num_inliers == inlier.sum() and res.inlier_ratio == pytest.approx(0.2)
    assert res.stats["reason"] == ""
    assert res.stats["residual_median"] < 0.3


def test_weights_steer_the_sampling_but_not_the_answer() -> None:
    src, dst, _, t, _, slot = make_candidates(outliers=0.85, seed=5)
    w = np.full(dst.shape[:2], 0.2)
    w[np.arange(len(src)), slot] = 0.6  # the head prefers the right slot (as a trained one does)
    res = solve_pose_4dof(src, dst, w, seed=1)
    assert res.success and np.linalg.norm(res.pose[:3, 3] - t) < 0.1
    with pytest.raises(ValueError):
        solve_pose_4dof(src, dst, np.zeros(dst.shape[:2]))
    with pytest.raises(ValueError):
        solve_pose_4dof(src, dst, np.ones((len(src), 2)))


def test_single_candidate_per_anchor_is_accepted() -> None:
    src, dst, _, t, *_ = make_candidates(outliers=0.5, k=1, seed=6)
    res = solve_pose_4dof(src, dst[:, 0], seed=0)  # (M, 3) is K = 1
    assert res.success and np.linalg.norm(res.pose[:3, 3] - t) < 0.1


# --- clean failures -------------------------------------------------------------------------


def _fails(res, reason: str) -> None:
    assert not res.success
    assert reason in res.stats["reason"], res.stats["reason"]
    np.testing.assert_array_equal(res.pose, np.eye(4))
    assert res.num_inliers == 0 and not res.inlier_mask.any()


def test_all_outliers_fail_cleanly() -> None:
    src, dst, *_ = make_candidates(m=300, outliers=1.0, seed=7)
    res = solve_pose_4dof(src, dst, seed=0)
    assert not res.success and res.stats["reason"]
    assert res.num_inliers == 0


def test_too_few_points_fail_cleanly() -> None:
    src, dst, *_ = make_candidates(m=40, outliers=0.0, seed=8)
    _fails(solve_pose_4dof(src[:1], dst[:1]), "fewer than 2")
    _fails(solve_pose_4dof(src[:0], dst[:0]), "fewer than 2")
    # Five perfect anchors: a pose, but below min_inliers.
    _fails(solve_pose_4dof(src[:5], dst[:5], seed=0), "too few inliers")


def test_collinear_inliers_fail_cleanly() -> None:
    rng = np.random.default_rng(9)
    s = np.linspace(-40, 40, 60)
    src = np.column_stack([s, 0.5 * s, -55.0 + 0.01 * s]) + rng.normal(0, 0.02, (60, 3))
    yaw, t = 0.7, UTM
    dst = src @ yaw_matrix(np.array(yaw)).T + t
    _fails(solve_pose_4dof(src, dst, seed=0), "one line")


def test_non_finite_input_fails_cleanly_and_bad_shapes_raise() -> None:
    src, dst, *_ = make_candidates(m=50, outliers=0.0, seed=10)
    dst[3, 1, 0] = np.nan
    _fails(solve_pose_4dof(src, dst), "NaN")
    with pytest.raises(ValueError):
        solve_pose_4dof(src[:, :2], dst)
    with pytest.raises(ValueError):
        solve_pose_4dof(src, dst[:10])


# --- the least-squares fit and determinism ---------------------------------------------------


def test_fit_4dof_is_exact() -> None:
    rng = np.random.default_rng(11)
    for _ in range(10):
        src = rng.uniform(-60, 60, (30, 3))
        yaw = float(rng.uniform(-np.pi, np.pi))
        t = UTM + rng.uniform(-500, 500, 3)
        dst = src @ yaw_matrix(np.array(yaw)).T + t
        got_yaw, got_t = fit_4dof(src, dst)
        assert abs((got_yaw - yaw + math.pi) % (2 * math.pi) - math.pi) < 1e-9
        np.testing.assert_allclose(got_t, t, rtol=0, atol=1e-6)
    # Weights: a zero-weight outlier does not move the fit.
    dst_bad = dst.copy()
    dst_bad[0] += [30.0, -20.0, 5.0]
    w = np.ones(len(src))
    w[0] = 0.0
    got_yaw, got_t = fit_4dof(src, dst_bad, w)
    assert abs((got_yaw - yaw + math.pi) % (2 * math.pi) - math.pi) < 1e-9
    np.testing.assert_allclose(got_t, t, rtol=0, atol=1e-6)


def test_yaw_matrix_is_a_rotation_about_z() -> None:
    yaws = np.array([0.0, 0.3, -2.0, math.pi])
    r = yaw_matrix(yaws)
    assert r.shape == (4, 3, 3)
    for m, a in zip(r, yaws, strict=True):
        np.testing.assert_allclose(m.T @ m, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(m @ [1.0, 0.0, 0.0], [math.cos(a), math.sin(a), 0.0], atol=1e-12)
        np.testing.assert_allclose(m[2], [0, 0, 1])


def test_same_seed_same_result_other_seed_same_pose() -> None:
    src, dst, _, t, *_ = make_candidates(seed=12)
    a = solve_pose_4dof(src, dst, seed=3)
    b = solve_pose_4dof(src, dst, seed=3)
    np.testing.assert_array_equal(a.pose, b.pose)
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)
    assert a.stats == b.stats
    assert a.success and np.linalg.norm(a.pose[:3, 3] - t) < 0.1
    c = solve_pose_4dof(src, dst, seed=4)
    assert c.success and np.linalg.norm(c.pose[:3, 3] - a.pose[:3, 3]) < 0.05


def test_params_validation_and_round_trip() -> None:
    p = Ransac4Params(inlier_threshold=1.5, min_inliers=12)
    assert Ransac4Params.from_dict(p.to_dict()) == p
    for bad in ({"inlier_threshold": 0.0}, {"confidence": 1.0}, {"max_rounds": 0}, {"final_threshold": -1}):
        with pytest.raises(ValueError):
            Ransac4Params(**bad)
    with pytest.raises(ValueError, match="unknown"):
        Ransac4Params.from_dict({"bogus": 1})


def test_early_stop_counts_candidates_not_anchors() -> None:
    """Half the anchors are right, each with one right candidate of three (equal weights).

    A pair is two right candidates with probability (0.5 / 3)^2 = 1/36, not 0.5^2 = 1/4: at 64
    pairs a round, 0.999 confidence (-ln 0.001 = 6.9 clean pairs expected) takes at least four
    rounds. Counting anchors instead (64 x 0.25 = 16 > 6.9) stops after the first.
    """
    src, dst, _, _, inlier, _ = make_candidates(m=400, outliers=0.5, seed=7)
    params = Ransac4Params(pairs_per_round=64, max_rounds=20, full_scored=8)
    res = solve_pose_4dof(src, dst, params=params, seed=7)
    assert res.success and np.array_equal(res.inlier_mask, inlier)
    assert res.stats["rounds"] >= math.ceil(-math.log(1 - params.confidence) / (64 / 36))


def test_clean_pair_probability_weighs_the_matched_candidates() -> None:
    from soar.pose.ransac4 import clean_pair_probability

    src, dst, yaw, t, inlier, slot = make_candidates(m=300, outliers=0.6, seed=2)
    w = np.ones(dst.shape[:2])
    p = clean_pair_probability(src, dst, w, yaw, t, thr=2.0)
    assert p == pytest.approx((inlier.mean() / 3) ** 2, rel=1e-9)
    w[np.flatnonzero(inlier), slot[inlier]] = 4.0  # the head puts its weight on the right cells
    right = 4.0 * inlier.sum()
    assert clean_pair_probability(src, dst, w, yaw, t, thr=2.0) == pytest.approx(
        (right / w.sum()) ** 2, rel=1e-9
    )


def test_refits_answer_to_the_most_inliers_not_the_previous_round(monkeypatch) -> None:
    """Refits losing 1.5 % a round: the second is within 98 % of the first refit but not of the best."""
    from soar.pose import ransac4

    m = 1000
    counts = iter([1000, 985, 970, 955])  # inliers under the start pose, then under each refit
    fits = iter(range(1, 10))

    def scripted_assign(sc, dc, yaw, t, thr):
        mask = np.zeros(m, dtype=bool)
        mask[: next(counts)] = True
        return mask, np.zeros(m, dtype=np.int64), np.full(m, 5.0)  # residuals above final_threshold

    monkeypatch.setattr(ransac4, "_assign", scripted_assign)
    monkeypatch.setattr(ransac4, "fit_4dof", lambda s, d, w=None: (float(next(fits)), np.zeros(3)))
    sc, dc = np.zeros((m, 3)), np.zeros((m, 1, 3))
    yaw, _, mask, _, _ = ransac4._polish(sc, dc, 0.0, np.zeros(3), Ransac4Params(refit_rounds=3))
    assert yaw == 1.0 and mask.sum() == 985  # the first refit kept, the second (970 < 980) refused
