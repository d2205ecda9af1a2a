"""The paper's metrics and the calibration metrics on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soar.metrics import (
    auroc,
    brier_score,
    calibration_summary,
    expected_calibration_error,
    plot_reliability,
    reliability_curve,
    rotation_error,
    sequence_summary,
    translation_error,
)


def _pose(angle_deg: float, axis: int = 2, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    i, j = [k for k in range(3) if k != axis]
    p = np.eye(4)
    p[i, i], p[i, j], p[j, i], p[j, j] = c, -s, s, c
    p[:3, 3] = t
    return p


def test_errors_on_known_poses() -> None:
    assert rotation_error(_pose(0), _pose(30)) == pytest.approx(30.0)
    assert rotation_error(_pose(10, axis=0), _pose(-15, axis=0)) == pytest.approx(25.0)
    assert rotation_error(_pose(0), _pose(180)) == pytest.approx(180.0)
    assert translation_error(_pose(0, t=(1, 2, 2)), _pose(45)) == pytest.approx(3.0)
    batch = np.stack([_pose(5), _pose(7)])
    assert np.allclose(rotation_error(np.stack([_pose(0)] * 2), batch), [5.0, 7.0])


def test_sequence_summary_counts() -> None:
    t = [1.0, 4.9, 4.0, 6.0, 0.5, math.nan]
    r = [1.0, 1.0, 6.0, 1.0, 5.0, math.nan]
    s = sequence_summary(t, r)
    # Successes (5 m AND 5 deg): frames 0, 1, 4; Recall@1 5 m: 0, 1, 2, 4; frame 5 has no pose.
    assert s["sr"] == pytest.approx(3 / 6)
    assert s["recall_5m"] == pytest.approx(4 / 6)
    assert s["rte_m"] == pytest.approx((1.0 + 4.9 + 0.5) / 3)
    assert s["rre_deg"] == pytest.approx((1.0 + 1.0 + 5.0) / 3)
    assert s["mean_t_m"] == pytest.approx(np.mean(t[:5])) and s["median_t_m"] == pytest.approx(4.0)
    assert s["median_r_deg"] == pytest.approx(1.0) and s["solved"] == pytest.approx(5 / 6)
    assert s["frames"] == 6


def test_sequence_summary_edge_cases() -> None:
    assert sequence_summary([], [])["frames"] == 0
    assert math.isnan(sequence_summary([9.0], [9.0])["rte_m"])
    with pytest.raises(ValueError):
        sequence_summary([1.0], [1.0, 2.0])


def test_calibration_metrics_hand_cases() -> None:
    assert brier_score([1.0, 0.0], [1, 0]) == 0.0
    assert brier_score([0.5, 0.5], [1, 0]) == 0.25
    # All in one bin at 0.8 with 50 % observed: ECE 0.3.
    assert expected_calibration_error([0.8] * 4, [1, 1, 0, 0]) == pytest.approx(0.3)
    # Two bins, each perfectly calibrated.
    assert expected_calibration_error([0.25] * 4 + [0.75] * 4, [1, 0, 0, 0, 1, 1, 1, 0]) == pytest.approx(0.0)
    curve = reliability_curve([0.25] * 4 + [0.75] * 4, [1, 0, 0, 0, 1, 1, 1, 0])
    assert curve["frequency"] == [0.25, 0.75] and curve["count"] == [4.0, 4.0]
    with pytest.raises(ValueError):
        brier_score([1.2], [1])


def test_auroc_ranks() -> None:
    assert auroc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert auroc([0.9, 0.8, 0.2, 0.1], [0, 0, 1, 1]) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], [0, 1, 0, 1]) == 0.5  # ties count half
    assert auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert math.isnan(auroc([0.1, 0.2], [1, 1]))


def test_reliability_plot(tmp_path) -> None:
    rng = np.random.default_rng(0)
    p = rng.random(200)
    y = rng.random(200) < p
    path = plot_reliability(p, y, tmp_path / "rel.png")
    assert path.stat().st_size > 1000
    assert calibration_summary(p, y)["ece"] < 0.15
