"""SoarNet: CIPCS -> softmax-free LoSWAtt -> pooled LoSWAtt stages -> regression head.

Reads bottom-up: blocks, pooling, the network. The forward takes the arrays of
``soar.geometry.FrameGeometry.as_arrays()`` by name (a dict) or positionally in the order
of ``SoarNet.input_names``; it returns (M, 3) offsets in metres from the scene centre.
"""

from __future__ import annotations

import torch
from torch import nn

from soar_paper.geometry import GeometryConfig, input_names
from soar_paper.nn.config import ModelConfig
from soar_paper.nn.loswatt import LoSWAtt


def mlp(dim: int, ratio: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, dim * ratio), nn.GELU(), nn.Linear(dim * ratio, dim))


class Block(nn.Module):
    """Pre-norm residual block: x + LoSWAtt(LN x), then x + MLP(LN x)."""

    def __init__(self, dim: int, attn: LoSWAtt, ratio: int) -> None:
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim), attn
        self.norm2, self.mlp = nn.LayerNorm(dim), mlp(dim, ratio)

    def forward(self, x: torch.Tensor, *order: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), *order)
        return x + self.mlp(self.norm2(x))


class FrameNorm(nn.Module):
    """Standardize each channel across the tokens of one frame (no running statistics).

    The first layer on constant input gives every token nearly the same vector plus a small
    geometry-dependent part; LayerNorm (per token) keeps the common part and the features
    stay nearly identical. Removing the frame mean per channel leaves only what differs
    between tokens. Statistics come from the frame itself at training and inference, so
    unlike BatchNorm there is no train/eval gap, and they do not depend on yaw or altitude.
    """

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mu = x.mean(dim=0, keepdim=True)
        var = (x - mu).pow(2).mean(dim=0, keepdim=True)
        return (x - mu) / torch.sqrt(var + self.eps) * self.weight + self.bias


class FirstLayer(nn.Module):
    """The first LoSWAtt on the CIPCS features.

    literal: the paper's layer inside a pre-norm residual block (the constant embedding stays
    on the residual path). soar: FrameNorm of the attention output itself, no constant
    residual, so the geometry the layer extracts is all that flows on.
    """

    def __init__(self, cfg: ModelConfig, attn: LoSWAtt) -> None:
        super().__init__()
        self.form = cfg.form
        d = cfg.init_dim
        if self.form == "literal":
            self.block = Block(d, attn, cfg.mlp_ratio)
        else:
            self.attn, self.norm = attn, FrameNorm(d)
            self.norm2, self.mlp = nn.LayerNorm(d), mlp(d, cfg.mlp_ratio)

    def forward(self, x: torch.Tensor, *order: torch.Tensor) -> torch.Tensor:
        if self.form == "literal":
            return self.block(x, *order)
        x = self.norm(self.attn(x, *order))
        return x + self.mlp(self.norm2(x))


class Pool(nn.Module):
    """Kernel-2 pooling: mean of the children's features (scatter-add), then a projection."""

    def __init__(self, dim_in: int, dim_out: int) -> None:
        super().__init__()
        self.proj, self.norm = nn.Linear(dim_in, dim_out), nn.LayerNorm(dim_out)

    def forward(self, x: torch.Tensor, parent: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
        zeros = torch.zeros_like(count).unsqueeze(1).repeat(1, x.shape[1])  # (M, C), M from the input
        # scatter_add exports as ScatterElements(reduction="add"); index_add's export overwrites duplicates
        pooled = zeros.scatter_add(0, parent.unsqueeze(1).expand(-1, x.shape[1]), x) / count.unsqueeze(1)
        return self.norm(self.proj(pooled))


class SoarNet(nn.Module):
    def __init__(self, cfg: ModelConfig, geom: GeometryConfig, target_scale: float = 1.0) -> None:
        super().__init__()
        if geom.num_levels != cfg.num_levels:
            raise ValueError(f"geometry has {geom.num_levels} levels, the model needs {cfg.num_levels}")
        need = cfg.orders_per_level(len(geom.orders))
        if any(g < n for g, n in zip(geom.orders_per_level, need, strict=True)):
            raise ValueError(
                f"geometry serializes {geom.orders_per_level} orders per level, model needs {need}"
            )
        self.cfg, self.geom = cfg, geom
        self.input_names = input_names(geom, xyz=cfg.xyz_input)
        self.register_buffer("target_scale", torch.tensor(float(target_scale)))
        soar = cfg.form == "soar"
        common = {"pos": not cfg.no_pos, "pos_values": soar, "pos_dim": cfg.pos_dim}
        common |= {"num_tokens": 3 if soar else 2, "token_hidden": cfg.token_hidden}

        d0 = cfg.init_dim
        self.cipcs = nn.Sequential(nn.Linear(3 if cfg.xyz_input else 1, d0), nn.GELU(), nn.Linear(d0, d0))
        first = LoSWAtt(
            d0, d0, cfg.init_heads, geom.half_windows[0], softmax=cfg.first_softmax,
            level_scale=geom.level_voxel(0), mean_free=soar, **common,
        )  # fmt: skip
        self.first = FirstLayer(cfg, first)
        self.reference = False
        self.pools, self.stages, self.block_orders = nn.ModuleList(), nn.ModuleList(), []
        dim_prev = d0
        for s, (dim, heads, nb) in enumerate(zip(cfg.dims, cfg.heads, cfg.blocks, strict=True)):
            level = s + 1
            self.pools.append(Pool(dim_prev, dim))
            blocks = nn.ModuleList()
            for b in range(nb):
                attn = LoSWAtt(
                    dim, dim, heads, geom.half_windows[level],
                    level_scale=geom.level_voxel(level), **common,
                )  # fmt: skip
                blocks.append(Block(dim, attn, cfg.mlp_ratio))
                self.block_orders.append((level, b % need[level]))
            self.stages.append(blocks)
            dim_prev = dim
        layers: list[nn.Module] = []
        width = dim_prev
        for _ in range(cfg.head_layers - 1):
            layers += [nn.Linear(width, cfg.head_width), nn.GELU()]
            width = cfg.head_width
        layers.append(nn.Linear(width, 3))
        self.head = nn.Sequential(*layers)

    def set_reference(self, on: bool = True) -> SoarNet:
        """Run the straightforward (slow) form of every layer: same function, for checks and benchmarks."""
        self.reference = on
        for mod in self.modules():
            if isinstance(mod, LoSWAtt):
                mod.reference = on
        return self

    def _inputs(self, args: tuple, kwargs: dict) -> dict[str, torch.Tensor]:
        if len(args) == 1 and isinstance(args[0], dict):
            d = args[0]
        elif args:
            if len(args) != len(self.input_names):
                raise ValueError(
                    f"expected {len(self.input_names)} inputs ({self.input_names}), got {len(args)}"
                )
            d = dict(zip(self.input_names, args, strict=True))
        else:
            d = kwargs
        missing = [n for n in self.input_names if n not in d]
        if missing:
            raise ValueError(f"missing network inputs: {missing}")
        return d

    def _order(self, d: dict[str, torch.Tensor], level: int, o: int) -> tuple[torch.Tensor, ...]:
        p = f"l{level}_o{o}_"
        return d[p + "perm"], d[p + "inv"], d[p + "tok"], d[p + "mask"]

    def encode(self, *args: object, **kwargs: object) -> list[torch.Tensor]:
        """Features after the first layer and after each stage (the last one feeds the head)."""
        d = self._inputs(args, kwargs)
        order0 = self._order(d, 0, 0)
        # CIPCS: the constant 1 for each voxel; the ablation feeds metres scaled to order one.
        # The constant gives every voxel the same features: one row stands for all of them
        # (LoSWAtt broadcasts it), which spares the first layer its per-voxel Q, K, V.
        if self.cfg.xyz_input:
            raw = d["xyz"] / 20.0
        else:
            raw = order0[3].new_ones(1, 1) if not self.reference else torch.ones_like(order0[3][:, :1])
        x0 = self.cipcs(raw)
        n0 = self.cfg.orders_per_level(len(self.geom.orders))[0]
        # each curve puts different neighbours in a window; averaging several curves makes
        # the first features depend less on where one curve's seams fall
        x = sum(self.first(x0, *self._order(d, 0, o)) for o in range(n0)) / n0
        feats = [x]
        bi = 0
        for s, (pool, blocks) in enumerate(zip(self.pools, self.stages, strict=True)):
            level = s + 1
            x = pool(x, d[f"l{level}_parent"], d[f"l{level}_count"])
            for block in blocks:
                x = block(x, *self._order(d, *self.block_orders[bi]))
                bi += 1
            feats.append(x)
        return feats

    def head_features(self, *args: object, **kwargs: object) -> torch.Tensor:
        """(M, C) what the regression head reads: the last stage's features, normalised if
        the config says so."""
        f = self.encode(*args, **kwargs)[-1]
        if self.cfg.head_norm:
            f = nn.functional.normalize(f, dim=-1) * f.shape[-1] ** 0.5
        return f

    def forward(self, *args: object, **kwargs: object) -> torch.Tensor:
        """(M, 3) offsets in metres of the coarse points from the scene centre."""
        return self.head(self.head_features(*args, **kwargs)) * self.target_scale
