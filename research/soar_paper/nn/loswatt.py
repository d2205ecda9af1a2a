"""LoSWAtt: attention over a sliding window of a serialized sequence with an invariant bias.

Window i holds sorted items i-k .. i+k (zeros off the ends). The straightforward form
(``reference_forward``) stacks 2k+1 shifted slices into (N, 2k+1, C) windows of keys and
values; on CPU that memory traffic, not arithmetic, is the cost. The fast form computes
the same sums without those tensors:

- Q K^T and the weighted sum of values as banded matmuls: the sequence is cut into blocks of
  B queries, each block meets its B + 2k keys in one matmul, and a static skew (pad,
  reshape, slice) picks the 2k+1 diagonals (and puts the weights back for the values).
- The token MLP's last layer is linear, so the value part of ``phi3`` is applied after the
  window sum: sum_j a_ij (W h_ij + b) = W (sum_j a_ij h_ij) + b sum_j a_ij.
- A single row of input features stands for the same features at every item (the constant
  CIPCS input): Q, K, V are then one vector, and only which slots exist matters.

Everything is static slices, reshapes and matmuls, so it exports to ONNX with a dynamic
point count.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

# queries per block of the banded matmul; B >= 2k, larger B wastes (B + 2k) / (2k + 1) work
BLOCK = 16


def window_slices(x: torch.Tensor, k: int) -> torch.Tensor:
    """(N, C) sorted sequence -> (N, 2k+1, C); slot d holds item i+d-k (zeros off the ends)."""
    pad = x.new_zeros(k, x.shape[1])
    xp = torch.cat([pad, x, pad], dim=0)
    w = 2 * k
    # negative ends keep every slice static, whatever N is
    return torch.stack([xp[d : d - w] if d < w else xp[w:] for d in range(w + 1)], dim=1)


def _halo_blocks(x: torch.Tensor, k: int, b: int, nb: int) -> torch.Tensor:
    """(N, C) -> (nb, b + 2k, C): block i holds items i*b - k .. i*b + b + k - 1 (zeros outside)."""
    n, c = x.shape
    xp = F.pad(x, (0, 0, k, nb * b - n + b - k))  # (nb*b + b, C)
    main = xp[: nb * b].view(nb, b, c)
    nxt = xp[b:].view(nb, b, c)[:, : 2 * k]  # the 2k rows after each block (2k <= b)
    return torch.cat([main, nxt], dim=1)


def _skew(m: torch.Tensor, w: int) -> torch.Tensor:
    """(..., B, L) block logits -> (..., B, w) band: out[i, d] = m[i, i + d]."""
    b, length = m.shape[-2:]
    flat = F.pad(m.flatten(-2), (0, b))  # row i of the (B, L+1) view starts at column i of row i
    return flat.view(*m.shape[:-2], b, length + 1)[..., :w]


def _unskew(a: torch.Tensor, length: int) -> torch.Tensor:
    """(..., B, w) band -> (..., B, L) block weights with a[i, d] at column i + d (inverse of _skew)."""
    b, w = a.shape[-2:]
    flat = F.pad(a, (0, length + 1 - w)).flatten(-2)[..., : b * length]
    return flat.view(*a.shape[:-2], b, length)


class TokenEncoder(nn.Module):
    """phi3: window tokens (r, theta[, dz]) -> per-slot positional keys (and values)."""

    def __init__(self, num_tokens: int, hidden: int, out: int, level_scale: float) -> None:
        super().__init__()
        self.num_tokens = num_tokens
        self.level_scale = level_scale
        self.mlp = nn.Sequential(nn.Linear(num_tokens, hidden), nn.GELU(), nn.Linear(hidden, out))
        # per column (r, theta, dz): divisor and whether it is log-compressed; not in state_dict
        self.register_buffer("scale", torch.tensor([level_scale, 1.0, level_scale][:num_tokens]), False)
        self.register_buffer("is_log", torch.tensor([True, False, True][:num_tokens]), False)

    def features(self, tok: torch.Tensor) -> torch.Tensor:
        # metres span 0.3 .. 100: compress distances so one MLP serves every level; r >= 0,
        # so its log1p(r/s) is the signed log1p of dz/s (asinh has no ONNX op), and all the
        # columns go through one set of elementwise ops instead of one set each
        t = tok[..., : self.num_tokens] / self.scale
        return torch.where(self.is_log, torch.sign(t) * torch.log1p(t.abs()), t)

    def hidden(self, tok: torch.Tensor) -> torch.Tensor:
        """The MLP up to its last (linear) layer: (..., hidden)."""
        return self.mlp[1](self.mlp[0](self.features(tok)))

    def forward(self, tok: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.features(tok))


class LoSWAtt(nn.Module):
    """One LoSWAtt layer: logits QK^T/sqrt(D) + Q2 K2^T/sqrt(D2), K2 = phi3(tokens).

    softmax=False is the paper's softmax-free first layer; ``mean_free`` divides its sum by
    the number of valid slots so truncated windows at the sequence ends keep the same scale.
    pos_values adds a second token projection to the values (as Point Transformer adds its
    positional encoding to the values): with constant input features it is the only path by
    which a window's geometry reaches more than one scalar per head.

    ``x`` is (N, Cin), or (1, Cin) for the same features at every item. ``reference = True``
    runs the straightforward form (for tests and benchmarks); both compute the same function.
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
        self.block = max(BLOCK, 2 * half_window)
        self.reference = False
        self.qkv = nn.Linear(dim_in, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        if pos:
            self.q2 = nn.Linear(dim_in, heads * pos_dim)
            extra = dim if self.pos_values else 0
            self.tok = TokenEncoder(num_tokens, token_hidden, heads * pos_dim + extra, level_scale)

    def forward(
        self, x: torch.Tensor, perm: torch.Tensor, inv: torch.Tensor, tok: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        if self.reference:
            return reference_forward(self, x.expand(perm.shape[0], -1), perm, inv, tok, mask)
        h, dh, hd2 = self.heads, self.head_dim, self.heads * self.pos_dim
        n = perm.shape[0]
        shared = x.shape[0] == 1  # one feature row for every item: no gather, Q K V are vectors
        xs = x if shared else x.index_select(0, perm)  # (N or 1, Cin) in curve order
        q, k, v = self.qkv(xs).chunk(3, dim=-1)
        if shared:
            qk = (q * k).view(h, dh).sum(-1) / math.sqrt(dh)  # (H,)
            valid = self._inside(n, mask)  # (N, W, 1)
            logits = valid * qk  # (N, W, H)
        else:
            logits = self._band_logits(q, k)
        if self.pos:
            hid = self.tok.hidden(tok)  # (N, W, J)
            w_out, b_out = self.tok.mlp[2].weight, self.tok.mlp[2].bias
            # q2 . (W2 h + b2) = (W2^T q2) . h + q2 . b2: no (N, W, H, D2) keys
            q2 = self.q2(xs).view(-1, h, self.pos_dim) / math.sqrt(self.pos_dim)  # (N or 1, H, D2)
            wk = w_out[:hd2].view(h, self.pos_dim, -1)  # (H, D2, J)
            qk2 = torch.bmm(q2.transpose(0, 1), wk).transpose(0, 1)  # (N or 1, H, J)
            pos = torch.matmul(hid, qk2[0].t()) if shared else torch.bmm(hid, qk2.transpose(1, 2))
            logits = logits + pos + (q2 * b_out[:hd2].view(h, self.pos_dim)).sum(-1).unsqueeze(1)
        a = self._weights(logits, mask)
        # (N, H, Dh); with one shared row only how much weight falls inside the sequence matters
        out = (a * valid).sum(1).unsqueeze(-1) * v.view(1, h, dh) if shared else self._band_values(a, v)
        if self.pos_values:
            # value part of phi3 after the window sum (its last layer is linear)
            g = torch.bmm(a.transpose(1, 2), hid)  # (N, H, J)
            wv = w_out[hd2:].view(h, dh, -1).transpose(1, 2)  # (H, J, Dh)
            out = out + torch.bmm(g.transpose(0, 1), wv).transpose(0, 1)
            out = out + a.sum(1).unsqueeze(-1) * b_out[hd2:].view(1, h, dh)
        return self.proj(out.reshape(n, self.dim)).index_select(0, inv)

    def _weights(self, logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(N, W, H) weights of the logits: a softmax over the valid slots, or (softmax-free) the
        masked logits, divided by the number of valid slots when ``mean_free``."""
        m = mask.unsqueeze(-1)  # (N, W, 1)
        if self.softmax:
            return torch.softmax(logits + (m - 1.0) * 1e4, dim=1)
        a = logits * m
        return a / m.sum(dim=1, keepdim=True) if self.mean_free else a

    def _inside(self, n: int, mask: torch.Tensor) -> torch.Tensor:
        """(N, W, 1): 1 where slot d of item i (item i + d - k) lies inside the sequence."""
        src = torch.arange(n, device=mask.device).unsqueeze(1) + torch.arange(
            -self.k, self.k + 1, device=mask.device
        )
        return ((src >= 0) & (src < n)).to(mask.dtype).unsqueeze(-1)

    def _band_logits(self, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(N, C) queries and keys in curve order -> (N, W, H) logits q_i . k_{i+d-k} / sqrt(Dh)."""
        n, h, dh, b = q.shape[0], self.heads, self.head_dim, self.block
        nb = (n + b - 1) // b
        qb = F.pad(q, (0, 0, 0, nb * b - n)).view(nb, b, h, dh).transpose(1, 2)  # (nb, H, B, Dh)
        kb = _halo_blocks(k, self.k, b, nb).view(nb, b + 2 * self.k, h, dh).permute(0, 2, 3, 1)
        band = _skew(torch.matmul(qb, kb), 2 * self.k + 1)  # (nb, H, B, W)
        return band.permute(0, 2, 3, 1).reshape(nb * b, 2 * self.k + 1, h)[:n] / math.sqrt(dh)

    def _band_values(self, a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """(N, W, H) weights, (N, C) values in curve order -> (N, H, Dh) sum_d a_id v_{i+d-k}."""
        n, h, dh, b = v.shape[0], self.heads, self.head_dim, self.block
        nb = (n + b - 1) // b
        length = b + 2 * self.k
        ab = F.pad(a, (0, 0, 0, 0, 0, nb * b - n)).view(nb, b, 2 * self.k + 1, h).permute(0, 3, 1, 2)
        vb = _halo_blocks(v, self.k, b, nb).view(nb, length, h, dh).transpose(1, 2)  # (nb, H, L, Dh)
        out = torch.matmul(_unskew(ab, length), vb)  # (nb, H, B, Dh)
        return out.transpose(1, 2).reshape(nb * b, h, dh)[:n]


def reference_forward(
    layer: LoSWAtt,
    x: torch.Tensor,
    perm: torch.Tensor,
    inv: torch.Tensor,
    tok: torch.Tensor,
    mask: torch.Tensor,
) -> torch.Tensor:
    """The layer's maths written out with materialised (N, 2k+1, C) windows (slow, for checks)."""
    h, dh = layer.heads, layer.head_dim
    xs = x.index_select(0, perm)  # (N, Cin) in curve order
    q, k, v = layer.qkv(xs).chunk(3, dim=-1)
    kw = window_slices(k, layer.k).unflatten(-1, (h, dh))  # (N, W, H, Dh)
    vw = window_slices(v, layer.k).unflatten(-1, (h, dh))
    logits = (q.unflatten(-1, (h, dh)).unsqueeze(1) * kw).sum(-1) / math.sqrt(dh)  # (N, W, H)
    if layer.pos:
        t = layer.tok(tok)  # (N, W, H*D2 [+ C])
        k2 = t[..., : h * layer.pos_dim].unflatten(-1, (h, layer.pos_dim))
        q2 = layer.q2(xs).unflatten(-1, (h, layer.pos_dim)).unsqueeze(1)
        logits = logits + (q2 * k2).sum(-1) / math.sqrt(layer.pos_dim)
        if layer.pos_values:
            vw = vw + t[..., h * layer.pos_dim :].unflatten(-1, (h, dh))
    a = layer._weights(logits, mask)
    out = (a.unsqueeze(-1) * vw).sum(dim=1).flatten(1)  # (N, C)
    return layer.proj(out).index_select(0, inv)
