"""The fast LoSWAtt computes the same function as the straightforward one, with the same weights.

Checked three ways: against a per-item gather loop written here (independent of both
forms), against ``reference_forward`` (the materialised-window form) for every layer
switch and sequence length around the block size, and for whole networks of every
form/ablation variant, outputs and gradients. Parameter names and counts are pinned so
existing checkpoints keep loading.
"""

from __future__ import annotations

import math

import pytest
import torch
from soar_paper.export import synthetic_scan
from soar_paper.geometry import preprocess, window_mask
from soar_paper.nn.config import named_config
from soar_paper.nn.loswatt import LoSWAtt, reference_forward
from soar_paper.nn.model import SoarNet
from soar_paper.nn.predict import to_tensors

# Builds a map or trains/exports a network: `make test-fast` leaves these out.
pytestmark = pytest.mark.slow

torch.set_num_threads(1)


def gather_loop(layer: LoSWAtt, x, perm, inv, tok, mask) -> torch.Tensor:
    """The layer's equations item by item: window j of sorted item i is item i + j - k."""
    n, w, h, dh = perm.shape[0], 2 * layer.k + 1, layer.heads, layer.head_dim
    xs = x.expand(n, -1)[perm]
    q, k, v = layer.qkv(xs).chunk(3, dim=-1)
    t = layer.tok(tok) if layer.pos else None
    q2 = layer.q2(xs) if layer.pos else None
    out = torch.zeros(n, layer.dim)
    for i in range(n):
        for hh in range(h):
            s = slice(hh * dh, (hh + 1) * dh)
            logits, vals = [], []
            for j in range(w):
                src = i + j - layer.k
                inside = 0 <= src < n
                kj = k[src, s] if inside else torch.zeros(dh)
                vj = v[src, s] if inside else torch.zeros(dh)
                lg = (q[i, s] * kj).sum() / math.sqrt(dh)
                if layer.pos:
                    p = slice(hh * layer.pos_dim, (hh + 1) * layer.pos_dim)
                    lg = lg + (q2[i, p] * t[i, j, : h * layer.pos_dim][p]).sum() / math.sqrt(layer.pos_dim)
                    if layer.pos_values:
                        vj = vj + t[i, j, h * layer.pos_dim :][s]
                logits.append(lg)
                vals.append(vj)
            lg, m = torch.stack(logits), mask[i]
            a = torch.softmax(lg + (m - 1) * 1e4, 0) if layer.softmax else lg * m
            if not layer.softmax and layer.mean_free:
                a = a / m.sum()
            out[i, s] = (a[:, None] * torch.stack(vals)).sum(0)
    return layer.proj(out)[inv]


def layer_inputs(n: int, k: int, dim_in: int, seed: int, shared: bool = False):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1 if shared else n, dim_in, generator=g)
    perm = torch.randperm(n, generator=g)
    inv = torch.argsort(perm)
    mask = torch.from_numpy(window_mask(n, k))
    tok = torch.randn(n, 2 * k + 1, 3, generator=g) * torch.tensor([3.0, 0.5, 2.0]) * mask[..., None]
    tok[..., 0] = tok[..., 0].abs()
    return x, perm, inv, tok, mask


SWITCHES = [
    {"softmax": True},
    {"softmax": False, "mean_free": True, "pos_values": True, "num_tokens": 3},
    {"softmax": False},
    {"softmax": True, "pos_values": True, "num_tokens": 3},
    {"softmax": True, "pos": False},
    {"softmax": False, "pos": False, "mean_free": True},
]


def make_layer(k: int, switches: dict, seed: int = 0) -> LoSWAtt:
    torch.manual_seed(seed)
    return LoSWAtt(12, 16, 4, k, pos_dim=4, token_hidden=8, level_scale=0.6, **switches)


@pytest.mark.parametrize("switches", SWITCHES)
@pytest.mark.parametrize("shared", [False, True])
def test_layer_matches_item_by_item_equations(switches: dict, shared: bool) -> None:
    layer = make_layer(2, switches)
    inputs = layer_inputs(11, 2, 12, seed=1, shared=shared)
    with torch.no_grad():
        torch.testing.assert_close(layer(*inputs), gather_loop(layer, *inputs), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("switches", SWITCHES)
@pytest.mark.parametrize(("n", "k"), [(1, 4), (3, 4), (16, 4), (17, 4), (50, 4), (40, 8), (33, 8), (70, 2)])
def test_layer_matches_materialised_windows(switches: dict, n: int, k: int) -> None:
    layer = make_layer(k, switches, seed=n)
    for shared in (False, True):
        x, perm, inv, tok, mask = layer_inputs(n, k, 12, seed=n + k, shared=shared)
        ref = reference_forward(layer, x.expand(n, -1), perm, inv, tok, mask)
        torch.testing.assert_close(layer(x, perm, inv, tok, mask), ref, rtol=1e-4, atol=1e-5)


def test_layer_gradients_match() -> None:
    layer = make_layer(4, SWITCHES[1])
    x, perm, inv, tok, mask = layer_inputs(45, 4, 12, seed=3)
    grads = []
    for fn in (layer, lambda *a: reference_forward(layer, *a)):
        layer.zero_grad()
        xx = x.clone().requires_grad_()
        (fn(xx, perm, inv, tok, mask) ** 2).sum().backward()
        grads.append([xx.grad, *(p.grad.clone() for p in layer.parameters())])
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


VARIANTS = {
    "soar": ("soar", {}),
    "literal": ("literal", {}),
    "xyz": ("soar", {"xyz_input": True}),
    "first_softmax": ("soar", {"first_softmax": True}),
    "no_pos": ("soar", {"no_pos": True}),
}
# parameter tensors and values of the cpu config as trained checkpoints hold them
PINNED = {"soar": (113, 581604), "literal": (113, 565604), "xyz": (113, 581732),
          "first_softmax": (113, 581604), "no_pos": (83, 533956)}  # fmt: skip


@pytest.fixture(scope="module")
def scans() -> list:
    return [synthetic_scan(700, seed=21), synthetic_scan(1500, seed=22)]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_network_matches_reference_form(variant: str, scans: list) -> None:
    form, switches = VARIANTS[variant]
    model_cfg, geom = named_config("cpu", form=form, **switches)
    torch.manual_seed(5)
    net = SoarNet(model_cfg, geom, target_scale=150.0)
    sd = net.state_dict()
    assert (len(sd), sum(t.numel() for t in sd.values())) == PINNED[variant]
    for points in scans:
        x = to_tensors(preprocess(points, geom).as_arrays(), net.input_names)
        with torch.no_grad():
            fast, ref = net.set_reference(False)(x), net.set_reference(True)(x)
        # FrameNorm divides by the frame's spread, which amplifies float32 rounding
        assert float((fast - ref).abs().max()) < 1e-4 * 150.0
        assert float((fast - ref).abs().max()) < 1e-4 * float(ref.abs().mean()) * 10


def test_network_gradients_match_reference_form(scans: list) -> None:
    model_cfg, geom = named_config("cpu")
    torch.manual_seed(6)
    net = SoarNet(model_cfg, geom, target_scale=150.0)
    x = to_tensors(preprocess(scans[0], geom).as_arrays(), net.input_names)
    grads = []
    for ref in (False, True):
        net.set_reference(ref).zero_grad()
        net(x).abs().mean().backward()
        grads.append({n: p.grad.clone() for n, p in net.named_parameters()})
    fast, ref = (torch.cat([g[n].flatten() for n in sorted(g)]) for g in grads)
    assert float((fast - ref).norm() / ref.norm()) < 1e-3
    # some gradients are zero in exact arithmetic (biases before FrameNorm): judge all on one scale
    for name, g in grads[0].items():
        torch.testing.assert_close(g, grads[1][name], rtol=1e-2, atol=1e-3 * float(ref.abs().max()), msg=name)
