"""A short run learns (loss clearly below the constant prediction); checkpoints round-trip."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from soar_paper.geometry import preprocess
from soar_paper.geometry.procedural import ProceduralScene
from soar_paper.nn.checkpoint import load_checkpoint
from soar_paper.nn.config import named_config
from soar_paper.nn.model import SoarNet
from soar_paper.nn.predict import TorchPredictor, to_tensors
from soar_paper.train import MemoryFrames, TrainOptions, train, world_targets

# Builds a map or trains/exports a network: `make test-fast` leaves these out.
pytestmark = pytest.mark.slow

SMALL = {"init_dim": 32, "dims": (32, 48, 64), "heads": (2, 2, 4), "blocks": (1, 1, 1)}

# one thread: the machine is shared and two threads oversubscribe it
torch.set_num_threads(1)


def small(**switches):
    model, geom = named_config("cpu", **switches)
    return replace(model, **SMALL, head_width=128, head_layers=3), geom


@pytest.fixture(scope="module")
def frames() -> list[tuple[np.ndarray, np.ndarray]]:
    scene = ProceduralScene.make(seed=5, extent=80, buildings=12)
    rng = np.random.default_rng(0)
    return [scene.scan(rng, 1500, radius=20) for _ in range(2)]


def constant_level(frames, centre: np.ndarray) -> float:
    """L1 of predicting the scene centre for every coarse point (what an untrained net does)."""
    _, geom = small()
    errs = []
    for pts, pose in frames:
        t = world_targets(preprocess(pts, geom).coarse_xyz, pose, centre)
        errs.append(np.abs(t - np.median(t, axis=0)).sum(axis=1).mean())
    return float(np.mean(errs))


def test_short_run_lowers_the_loss_below_the_constant_prediction(frames, tmp_path) -> None:
    model, geom = small()
    opts = TrainOptions(steps=60, augment=0.0, progress=False, warmup_steps=5, threads=1)
    losses: list[float] = []
    one = MemoryFrames(frames[:1])
    summary = train(one, model, geom, opts, tmp_path, on_step=lambda s, l, n: losses.append(l))
    const = constant_level(frames[:1], np.asarray(summary["scene_centre"]))
    assert np.mean(losses[-5:]) < 0.75 * const, (const, losses[:3], losses[-5:])


def test_checkpoint_round_trip_and_resume(frames, tmp_path) -> None:
    model, geom = small()
    opts = TrainOptions(steps=3, augment=1.0, progress=False, threads=1)
    train(MemoryFrames(frames), model, geom, opts, tmp_path)
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt.step == 3 and ckpt.model_config == model and ckpt.geometry_config == geom
    pred = TorchPredictor(tmp_path / "last.pt")
    pts, _ = frames[0]
    a, b = pred.predict(pts), TorchPredictor(tmp_path / "last.pt").predict(pts)
    assert a.dst.dtype == np.float64 and a.src.shape == a.dst.shape
    np.testing.assert_array_equal(a.dst, b.dst)
    # the predictor adds the stored float64 centre to the network's offsets
    net = ckpt.build_model()
    geo = preprocess(pts, geom)
    with torch.no_grad():
        off = net(to_tensors(geo.as_arrays(), net.input_names)).double().numpy()
    np.testing.assert_allclose(a.dst, off + ckpt.scene_centre, atol=1e-4)
    # resume continues from the stored step with the stored optimizer
    summary = train(MemoryFrames(frames), model, geom, replace(opts, steps=5), tmp_path, resume=True)
    assert summary["step"] == 5 and load_checkpoint(tmp_path / "last.pt").step == 5
    with pytest.raises(ValueError, match="another configuration"):
        train(MemoryFrames(frames), replace(model, init_dim=16), geom, opts, tmp_path, resume=True)


def test_bad_checkpoint_gets_a_clear_error(tmp_path) -> None:
    (tmp_path / "x.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint"):
        load_checkpoint(tmp_path / "x.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


@pytest.mark.parametrize(
    "switches",
    [{}, {"form": "literal"}, {"xyz_input": True}, {"first_softmax": True}, {"no_pos": True}],
)
def test_every_variant_runs_forward_and_backward(frames, switches) -> None:
    model, geom = small(**switches)
    net = SoarNet(model, geom, 10.0)
    geo = preprocess(frames[0][0], geom)
    inputs = to_tensors(geo.as_arrays(), net.input_names)
    out = net(inputs)
    assert out.shape == (len(geo.coarse_xyz), 3)
    out.abs().mean().backward()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)
    # positional call in input_names order gives the same answer (the ONNX calling convention)
    torch.testing.assert_close(net(*[inputs[n] for n in net.input_names]), out)
    with pytest.raises(ValueError, match="missing"):
        net({})


def test_mismatched_geometry_is_rejected() -> None:
    model, geom = small()
    with pytest.raises(ValueError, match="levels"):
        SoarNet(model, replace(geom, half_windows=(2, 2), orders_per_level=(1, 1)))
