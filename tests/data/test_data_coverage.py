"""Flights over a large scene cover it as the 320 m benchmark's flights cover theirs."""

from __future__ import annotations

import numpy as np
import pytest

from soar.data.flights import coverage, default_plans, fly


def _covered(extent: float, frames: int, radius: float = 50.0) -> float:
    """Share of the scene (a 20 m grid) within ``radius`` of a training flight's positions."""
    plans = default_plans(np.random.default_rng([0, 2, 1]), extent)
    pos = np.concatenate(
        [
            fly(plans[s], np.random.default_rng([0, 2, 2, int(s)]), extent / 2, 0.0, frames, 1.0)[0][:, :2, 3]
            for s in ("01", "02")
        ]
    )
    g = np.arange(-extent / 2 + 10, extent / 2, 20.0)
    grid = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    near = [
        (np.linalg.norm(chunk[:, None] - pos[None], axis=2) < radius).any(1)
        for chunk in np.array_split(grid, 20)
    ]
    return float(np.concatenate(near).mean())


def test_the_reference_scene_keeps_its_plan() -> None:
    c = coverage(320.0)
    assert c.frames == 200 and c.speed_scale == 1.0
    plans = default_plans(np.random.default_rng(5), 320.0)
    assert plans == default_plans(np.random.default_rng(5))  # the same bytes as before
    assert coverage(120.0).frames == 200  # smaller scenes: today's default


@pytest.mark.parametrize("extent", [640.0, 1000.0])
def test_larger_scenes_get_frames_and_speed_that_cover_them(extent: float) -> None:
    c = coverage(extent)
    assert 1.0 < c.speed_scale <= 2.0 and c.frames > 200
    reference = _covered(320.0, 200)  # measured: 0.84
    assert _covered(extent, c.frames) >= reference - 0.05  # measured: 0.84 at 640 m and 1 km
    assert _covered(extent, 200) < reference - 0.1  # 200 frames do not (0.71, 0.38)


def test_coverage_refuses_a_bad_extent() -> None:
    with pytest.raises(ValueError, match="extent"):
        coverage(0.0)
