"""Space-filling curve codes of integer grid coordinates (vectorised numpy).

Morton (z-order) interleaves the bits of x, y, z; Hilbert follows Skilling's transpose
algorithm ("Programming the Hilbert curve", 2004), whose consecutive codes are always
face-adjacent cells. The "-trans" variants swap x and y before encoding, as in
Point Transformer V3, so that a second order breaks the first one's seams elsewhere.
"""

from __future__ import annotations

import numpy as np


def _check_grid(grid: np.ndarray, bits: int) -> np.ndarray:
    grid = np.asarray(grid)
    if grid.ndim != 2 or grid.shape[1] != 3:
        raise ValueError(f"grid coordinates must be (N, 3), got {grid.shape}")
    if not 1 <= bits <= 21:
        raise ValueError(f"bits must be in 1..21, got {bits}")
    g = grid.astype(np.int64)
    if g.size and (g.min() < 0 or g.max() >= (1 << bits)):
        raise ValueError(f"grid coordinates must lie in [0, 2^{bits})")
    return g


def morton_encode(grid: np.ndarray, bits: int) -> np.ndarray:
    """Bit ``b`` of x goes to bit 3b, of y to 3b+1, of z to 3b+2."""
    g = _check_grid(grid, bits)
    code = np.zeros(len(g), dtype=np.int64)
    for b in range(bits):
        for axis in range(3):
            code |= ((g[:, axis] >> b) & 1) << (3 * b + axis)
    return code


def hilbert_encode(grid: np.ndarray, bits: int) -> np.ndarray:
    """3D Hilbert index (0 .. 8^bits - 1) of each cell."""
    g = _check_grid(grid, bits)
    x = [g[:, 0].copy(), g[:, 1].copy(), g[:, 2].copy()]
    # inverse undo of the excess work (Skilling's AxesToTranspose)
    q = 1 << (bits - 1)
    while q > 1:
        p = q - 1
        for i in range(3):
            hit = (x[i] & q) != 0
            # where bit set: invert the low bits of x[0]; else exchange low bits of x[0] and x[i]
            t = (x[0] ^ x[i]) & p
            x0_inv = x[0] ^ p
            x0_swp = x[0] ^ t
            xi_swp = x[i] ^ t
            if i == 0:
                x[0] = np.where(hit, x0_inv, x[0])
            else:
                x[i] = np.where(hit, x[i], xi_swp)
                x[0] = np.where(hit, x0_inv, x0_swp)
        q >>= 1
    # Gray encode
    for i in range(1, 3):
        x[i] = x[i] ^ x[i - 1]
    t = np.zeros(len(g), dtype=np.int64)
    q = 1 << (bits - 1)
    while q > 1:
        t = np.where((x[2] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    x = [xi ^ t for xi in x]
    # interleave the transposed form: most significant bit of x[0] first
    code = np.zeros(len(g), dtype=np.int64)
    for b in range(bits - 1, -1, -1):
        for i in range(3):
            code = (code << 1) | ((x[i] >> b) & 1)
    return code


def order_code(grid: np.ndarray, bits: int, order: str) -> np.ndarray:
    """Code of each cell along one of the orders "z", "z-trans", "hilbert", "hilbert-trans"."""
    grid = np.asarray(grid)
    if order.endswith("-trans"):
        grid = grid[:, [1, 0, 2]]
    base = order.removesuffix("-trans")
    if base == "z":
        return morton_encode(grid, bits)
    if base == "hilbert":
        return hilbert_encode(grid, bits)
    raise ValueError(f"unknown order {order!r}")


def sort_order(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(perm, inverse): ``x[perm]`` is sorted by code and ``x[perm][inverse] == x``."""
    perm = np.argsort(codes, kind="stable").astype(np.int64)
    inverse = np.empty_like(perm)
    inverse[perm] = np.arange(len(perm), dtype=np.int64)
    return perm, inverse
