"""LoSWAtt: attention over a sliding window of a serialized sequence with an invariant bias.

Windows are built from the sorted sequence by one gather, zero padding of k rows at both
ends and 2k+1 static shifted slices (no per-neighbour index gathers: those measured about
5 times slower here, and static slices export to ONNX with a dynamic point count).
"""

from __future__ import annotations

import math

import torch
from torch import nn


def window_slices(x: torch.Tensor, k: int) -> torch.Tensor:
    """(N, C) sorted sequence -> (N, 2k+1, C); slot d holds item i+d-k (zeros off the ends)."""
    pad = x.new_zeros(k, x.shape[1])
    xp = torch.cat([pad, x, pad], dim=0)
    w = 2 * k
    # negative ends keep every slice static, whatever N is
    return torch.stack([xp[d : d - w] if d < w else xp[w:] for d in range(w + 1)], dim=1)


class TokenEncoder(nn.Module):
    """phi3: window tokens (r, theta[, dz]) -> per-slot positional keys (and values)."""

    def __init__(self, num_tokens: int, hidden: int, out: int, level_scale: float) -> None:
        super().__init__()
        self.num_tokens = num_tokens
        self.level_scale = level_scale
        self.mlp = nn.Sequential(nn.Linear(num_tokens, hidden), nn.GELU(), nn.Linear(hidden, out))

    def forward(self, tok: torch.Tensor) -> torch.Tensor:
        # metres span 0.3 .. 100: compress distances so one MLP serves every level
        r = torch.log1p(tok[..., 0:1] / self.level_scale)
        feats = [r, tok[..., 1:2]]
        if self.num_tokens == 3:
            dz = tok[..., 2:3] / self.level_scale
            feats.append(torch.sign(dz) * torch.log1p(dz.abs()))  # signed log: asinh has no ONNX op
        return self.mlp(torch.cat(feats, dim=-1))


class LoSWAtt(nn.Module):
    """One LoSWAtt layer: logits QK^T/sqrt(D) + Q2 K2^T/sqrt(D2), K2 = phi3(tokens).

    softmax=False is the paper's softmax-free first layer; ``mean_free`` divides its sum by
    the number of valid slots so truncated windows at the sequence ends keep the same scale.
    pos_values adds a second token projection to the values (as Point Transformer adds its
    positional encoding to the values): with constant input features it is the only path by
    which a window's geometry reaches more than one scalar per head.
    """

    def __init__(
        self,
        dim_in: int,
        dim: int,
        heads: int,
        half_window: int,
        *,
        softmax: bool = True,
        pos: bool = True,
        pos_values: bool = False,
        pos_dim: int = 16,
        num_tokens: int = 2,
        token_hidden: int = 32,
        level_scale: float = 0.3,
        mean_free: bool = False,
    ) -> None:
        super().__init__()
        self.dim, self.heads, self.k = dim, heads, half_window
        self.head_dim = dim // heads
        self.softmax, self.pos, self.pos_values, self.mean_free = softmax, pos, pos_values and pos, mean_free
        self.pos_dim = pos_dim
        self.qkv = nn.Linear(dim_in, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        if pos:
            self.q2 = nn.Linear(dim_in, heads * pos_dim)
            extra = dim if self.pos_values else 0
            self.tok = TokenEncoder(num_tokens, token_hidden, heads * pos_dim + extra, level_scale)

    def forward(
        self, x: torch.Tensor, perm: torch.Tensor, inv: torch.Tensor, tok: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        h, dh = self.heads, self.head_dim
        xs = x.index_select(0, perm)  # (N, Cin) in curve order
        q, k, v = self.qkv(xs).chunk(3, dim=-1)
        kw = window_slices(k, self.k).unflatten(-1, (h, dh))  # (N, W, H, Dh)
        vw = window_slices(v, self.k).unflatten(-1, (h, dh))
        logits = (q.unflatten(-1, (h, dh)).unsqueeze(1) * kw).sum(-1) / math.sqrt(dh)  # (N, W, H)
        if self.pos:
            t = self.tok(tok)  # (N, W, H*D2 [+ C])
            k2 = t[..., : h * self.pos_dim].unflatten(-1, (h, self.pos_dim))
            q2 = self.q2(xs).unflatten(-1, (h, self.pos_dim)).unsqueeze(1)
            logits = logits + (q2 * k2).sum(-1) / math.sqrt(self.pos_dim)
            if self.pos_values:
                vw = vw + t[..., h * self.pos_dim :].unflatten(-1, (h, dh))
        m = mask.unsqueeze(-1)  # (N, W, 1)
        if self.softmax:
            a = torch.softmax(logits + (m - 1.0) * 1e4, dim=1)
        else:
            a = logits * m
            if self.mean_free:
                a = a / m.sum(dim=1, keepdim=True)
        out = (a.unsqueeze(-1) * vw).sum(dim=1).flatten(1)  # (N, C)
        return self.proj(out).index_select(0, inv)
