"""The request's gravity prior is checked against the map on every request (soar.pipeline).

The head is replaced by an oracle that knows each anchor's true world position (plus noise and
a wrong second candidate), so what is tested is the route's handling of the prior alone.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("open3d")

from soar.geometry.descriptors import DescriptorConfig, ScanDescriptors
from soar.geometry.gravity import GravityPrior, angle_deg
from soar.mapconfig import CellMapConfig
from soar.pipeline import CellPipeline, prior_tolerance_deg
from soar.pose import RansacParams
from soar.pose.ransac4 import Ransac4Params

pytestmark = pytest.mark.slow  # a simulated town scene and several solves


class OraclePipeline(CellPipeline):
    """A cell pipeline whose head predicts the true world position of every anchor."""

    def __init__(self, pose: np.ndarray, seed: int = 0) -> None:
        manifest = {
            "descriptors": DescriptorConfig(max_anchors=512, max_neighbours=2048).to_dict(),
            "ransac4": Ransac4Params().to_dict(),
            "ransac": RansacParams().to_dict(),
            "confidence": {},
            "scene_centre": [0.0, 0.0, 0.0],
            "geometry": {"voxel_size": 0.5},
        }
        super().__init__(session=None, config=CellMapConfig.from_manifest(manifest))
        self.truth = pose
        self.rng = np.random.default_rng(seed)

    def predict(self, desc: ScanDescriptors) -> tuple[np.ndarray, np.ndarray]:
        sensor = desc.anchors @ desc.levelling  # levelled rows -> sensor rows
        world = sensor @ self.truth[:3, :3].T + self.truth[:3, 3]
        world = world + self.rng.normal(0, 0.2, world.shape)
        wrong = world + self.rng.uniform(-60, 60, world.shape) * [1, 1, 0.1]
        return np.stack([world, wrong], axis=1), np.tile([0.7, 0.3], (len(world), 1))


@pytest.fixture(scope="module")
def scan():
    from soar.data.lidar import LidarSimulator
    from soar.data.scenes import build_scene
    from soar.data.sensor import preset

    scene = build_scene("town", seed=1, extent=120.0)
    sim = LidarSimulator(scene.vertices, scene.faces, preset("os1-32-512"))
    pose = np.eye(4)
    pose[:3, 3] = [5.0, -8.0, float(scene.ground_height(np.array([[5.0, -8.0]]))[0]) + 55.0]
    return sim.scan(pose, np.random.default_rng(0)), pose


def _tilted(deg: float, sigma: float) -> GravityPrior:
    a = np.radians(deg)
    return GravityPrior((np.sin(a), 0.0, -np.cos(a)), sigma)


def _rot_err(pose: np.ndarray, truth: np.ndarray) -> float:
    return angle_deg(pose[:3, :3] @ [0.0, 0.0, 1.0], truth[:3, :3] @ [0.0, 0.0, 1.0])


def test_a_bad_prior_with_an_overconfident_sigma_is_corrected(scan) -> None:
    points, truth = scan
    pipe = OraclePipeline(truth)
    prior = _tilted(5.0, 0.3)  # the truth is 5 degrees off the prior, which claims 0.3
    out = pipe.localize(points, prior)
    assert out.gravity_source == "request_corrected"
    assert out.result.success
    assert out.result.stats["prior_disagreement_deg"] > prior_tolerance_deg(0.3)
    assert _rot_err(out.pose, truth) < 0.5  # levelled with the map's vertical, not the prior's
    assert np.linalg.norm(out.pose[:3, 3] - truth[:3, 3]) < 1.0


def test_a_good_prior_is_kept(scan) -> None:
    points, truth = scan
    out = OraclePipeline(truth).localize(points, _tilted(0.2, 0.3))
    assert out.gravity_source == "request"
    assert out.result.stats["prior_disagreement_deg"] < prior_tolerance_deg(0.3)
    assert _rot_err(out.pose, truth) < 0.5


def test_an_honest_wide_prior_is_combined_with_the_map(scan) -> None:
    points, truth = scan
    out = OraclePipeline(truth).localize(points, _tilted(4.0, 4.0))
    assert out.gravity_source == "request_corrected"  # consistent, but the map knows it better
    assert _rot_err(out.pose, truth) < 0.5


def test_tolerance_grows_with_the_prior_sigma() -> None:
    assert prior_tolerance_deg(0.3) == pytest.approx(3 * np.hypot(0.3, 0.5))
    assert prior_tolerance_deg(0.0) >= 1.0
    assert prior_tolerance_deg(5.0) > 15.0
