"""The head trains on a cached feature buffer and lowers the error; the assembled checkpoint agrees."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from soar.fastmap.assemble import assemble
from soar.fastmap.buffer import FeatureBuffer, extract_buffer, scene_centre
from soar.fastmap.encoder import make_head, random_encoder
from soar.fastmap.head import HeadOptions, buffer_error, train_head
from soar.fastmap.synthframes import simulate_scene
from soar.geometry import GeometryConfig
from soar.nn.config import ModelConfig
from soar.nn.predict import TorchPredictor

TINY = ModelConfig(
    init_dim=16, init_heads=2, dims=(16, 16, 24), heads=(2, 2, 2), blocks=(1, 1, 1),
    pos_dim=4, token_hidden=8, head_width=32, head_layers=2,
)  # fmt: skip
GEOM = GeometryConfig(voxel_size=0.6, half_windows=(2, 2, 2, 4), orders_per_level=TINY.orders_per_level())


class Frames:
    def __init__(self, points: list[np.ndarray], poses: np.ndarray) -> None:
        self.points, self.poses = points, poses

    def __len__(self) -> int:
        return len(self.points)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.points[i], self.poses[i]


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory):
    torch.set_num_threads(1)
    sc = simulate_scene("lab", seed=4242, frames=4, extent=160.0)
    # thin the scans so the tiny test stays fast; the geometry stays that of a real flight
    src = Frames([p[::3] for p in sc.points], sc.poses)
    enc = random_encoder(TINY, GEOM, seed=0)
    net = enc.build()
    centre, scale = scene_centre(src, GEOM)
    buf = extract_buffer(net, src, centre, copies=2, progress=False)
    path = tmp_path_factory.mktemp("buf") / "buffer.pt"
    buf.save(path)
    return enc, src, centre, scale, path


def test_buffer_roundtrip_and_shapes(setup) -> None:
    enc, src, _, _, path = setup
    buf = FeatureBuffer.load(path)
    assert buf.features.dtype == torch.float16 and buf.features.shape[1] == enc.feature_dim
    assert buf.targets.shape == (len(buf), 3) and len(buf.frames) == len(buf)
    assert set(buf.frames.tolist()) == set(range(len(src)))
    assert torch.isfinite(buf.targets).all()


def informative_buffer(n: int = 8000, dim: int = 32, seed: int = 0) -> tuple[FeatureBuffer, float]:
    """A buffer whose features determine the targets (random Fourier features of the position),
    as a trained encoder's would: the head trainer has to recover the mapping."""
    g = torch.Generator().manual_seed(seed)
    targets = (torch.rand(n, 3, generator=g) - 0.5) * 100.0
    proj = torch.randn(3, dim // 2, generator=g) / 25.0
    z = targets @ proj
    feats = torch.cat([torch.sin(z), torch.cos(z)], dim=1)
    return FeatureBuffer(feats.to(torch.float16), targets, torch.zeros(n, dtype=torch.int32)), 50.0


def test_head_lowers_error_on_cached_buffer(tmp_path) -> None:
    buf, scale = informative_buffer()
    buf.save(tmp_path / "buffer.pt")
    buf = FeatureBuffer.load(tmp_path / "buffer.pt")
    torch.manual_seed(0)
    before = buffer_error(make_head(buf.features.shape[1], 64, 3), buf, scale)
    opts = HeadOptions(width=64, layers=3, steps=300, batch=512, threads=1)
    head, info = train_head(buf, scale, opts, False)
    after = buffer_error(head, buf, scale)
    spread = float((buf.targets - buf.targets.mean(0)).norm(dim=-1).median())
    assert info["final_loss_m"] < 0.5 * info["first_loss_m"]
    assert after < 0.3 * before and after < 0.3 * spread, (before, after, spread)


def test_head_on_real_encoder_buffer_does_not_diverge(setup) -> None:
    """On features of a real (untrained, tiny) encoder the loss must still go down, if little."""
    _, _, _, scale, path = setup
    buf = FeatureBuffer.load(path)
    head, info = train_head(
        buf, scale, HeadOptions(width=64, layers=3, steps=150, batch=1024, threads=1), False
    )
    assert info["final_loss_m"] < info["first_loss_m"]
    assert (
        buffer_error(head, buf, scale)
        < float((buf.targets - buf.targets.mean(0)).norm(dim=-1).median()) * 1.05
    )


def test_assembled_checkpoint_reproduces_the_head(setup) -> None:
    enc, src, centre, scale, path = setup
    buf = FeatureBuffer.load(path)
    head, _ = train_head(buf, scale, HeadOptions(width=32, layers=2, steps=50, batch=512, threads=1), False)
    ckpt = assemble(enc, head, centre, scale)
    assert ckpt.model_config.head_width == 32 and ckpt.model_config.head_layers == 2
    pts, _ = src.load(0)
    corr = TorchPredictor(ckpt).predict(pts)
    rows = buf.frames == 0
    first = torch.nonzero(rows).flatten()[: len(corr.dst)]  # copy 0 of frame 0 comes first
    with torch.no_grad():
        expect = (head(buf.features[first].float()) * scale).double().numpy() + centre
    np.testing.assert_allclose(corr.dst, expect, atol=0.1)  # float16 buffer rounding


def test_normalised_head_features_survive_assembly_and_export(setup, tmp_path) -> None:
    """A head trained on normalised features is assembled with the same normalisation, so
    the checkpoint and its ONNX export predict what the head predicted on the buffer."""
    from soar.export import export_onnx

    enc, src, centre, scale, _ = setup
    buf = extract_buffer(enc.build(head_norm=True), src, centre, progress=False)
    norms = buf.features.float().norm(dim=-1)
    assert torch.allclose(norms, torch.full_like(norms, enc.feature_dim**0.5), rtol=1e-2)
    head, _ = train_head(buf, scale, HeadOptions(width=32, layers=2, steps=50, batch=512, threads=1), False)
    ckpt = assemble(enc, head, centre, scale, head_norm=True)
    assert ckpt.model_config.head_norm
    pts, _ = src.load(0)
    corr = TorchPredictor(ckpt).predict(pts)
    first = torch.nonzero(buf.frames == 0).flatten()[: len(corr.dst)]
    with torch.no_grad():
        expect = (head(buf.features[first].float()) * scale).double().numpy() + centre
    np.testing.assert_allclose(corr.dst, expect, atol=0.1)
    assert export_onnx(ckpt.build_model(), ckpt.geometry_config, tmp_path / "m.onnx").parity_max_abs_m < 1e-2


def test_bad_inputs_give_clear_errors() -> None:
    with pytest.raises(ValueError):
        HeadOptions(steps=0)
    empty = FeatureBuffer(
        torch.zeros(0, 8, dtype=torch.float16), torch.zeros(0, 3), torch.zeros(0, dtype=torch.int32)
    )
    with pytest.raises(ValueError, match="empty"):
        train_head(empty, 1.0, HeadOptions(steps=1), False)
