"""Theorem 1 as a property: yawing a scan barely changes the constant-input encoder's features.

Serialization itself changes with the rotation (the paper's bounded perturbation), so the
features are compared per coarse point, matched by position after undoing the rotation.
"""

import numpy as np
import pytest
import torch
from soar_paper.geometry import preprocess
from soar_paper.geometry.procedural import ProceduralScene
from soar_paper.nn.config import named_config
from soar_paper.nn.model import SoarNet
from soar_paper.nn.predict import to_tensors

# Builds a map or trains/exports a network: `make test-fast` leaves these out.
pytestmark = pytest.mark.slow

TINY = {"init_dim": 32, "dims": (32, 48, 64), "heads": (2, 2, 4), "blocks": (1, 1, 1)}

# one thread: the machine is shared and two threads oversubscribe it
torch.set_num_threads(1)


def tiny(**switches):
    from dataclasses import replace

    model, geom = named_config("cpu", **switches)
    model = replace(model, **TINY, head_width=64, head_layers=2)
    return model, geom


def yaw(points: np.ndarray, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return points @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T


def relative_change(net: SoarNet, pts: np.ndarray, a: float) -> float:
    geo0, geo1 = preprocess(pts, net.geom), preprocess(yaw(pts, a).astype(np.float32), net.geom)
    with torch.no_grad():
        f0 = net.encode(to_tensors(geo0.as_arrays(), net.input_names))[-1].numpy()
        f1 = net.encode(to_tensors(geo1.as_arrays(), net.input_names))[-1].numpy()
    back = yaw(geo1.coarse_xyz, -a)
    d = np.linalg.norm(geo0.coarse_xyz[:, None] - back[None], axis=-1)
    j = d.argmin(axis=1)
    close = d[np.arange(len(j)), j] < 0.2 * net.geom.level_voxel(net.geom.num_levels - 1)
    # measured against how much features differ between points of one scan (a constant
    # feature map would otherwise look perfectly invariant)
    spread = np.linalg.norm(f0 - f0.mean(axis=0), axis=1).mean()
    return float(np.median(np.linalg.norm(f0[close] - f1[j[close]], axis=1)) / spread)


@pytest.fixture(scope="module")
def scan() -> np.ndarray:
    return ProceduralScene.make(seed=3, extent=80, buildings=12).scan(
        np.random.default_rng(0), 2500, radius=25
    )[0]


@pytest.mark.parametrize("form", ["soar", "literal"])
def test_yaw_changes_constant_input_features_far_less_than_xyz_input(scan: np.ndarray, form: str) -> None:
    torch.manual_seed(0)
    invariant = SoarNet(*tiny(form=form)).eval()
    torch.manual_seed(0)
    xyz = SoarNet(*tiny(form=form, xyz_input=True)).eval()
    for a in (2.0, np.pi / 2):
        inv, ref = relative_change(invariant, scan, a), relative_change(xyz, scan, a)
        # the remaining change is the serialization's: other curve neighbours enter the windows
        assert inv < 0.9, (a, inv)
        assert inv < 0.7 * ref, (a, inv, ref)


def test_the_identity_changes_nothing(scan: np.ndarray) -> None:
    torch.manual_seed(0)
    assert relative_change(SoarNet(*tiny()).eval(), scan, 0.0) < 1e-6
