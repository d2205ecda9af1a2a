"""The range channel of a sensor range image: a lossless coder of quantized ranges.

The range channel is coded as an image: empty cells in a bitmap, every filled cell
predicted from its causal neighbours in the filled grid (empty cells repeat their left
neighbour), the predictor chosen per 32-column block among left, plane
(left + up - up-left) and up, whichever the block's residuals cost least. A residual is
zigzag-mapped and split into a one-byte symbol (its bit length and the two bits below its
top bit, small values as themselves) that zstd's Huffman stage codes well, and its
remaining low bits, packed raw. Every stage decodes row by row with numpy (a segmented
cumulative sum per row), never point by point.
"""

from __future__ import annotations

import struct

import numpy as np

from soar_client import codec_bits as bits
from soar_client.codec_bits import CodecError

_LENGTHS = struct.Struct("<III")  # the bitmap's, the predictor choices' and the symbols' zstd frames
BLOCK = 32  # columns per predictor choice: 2 bits of side information per 32 cells
_PREDICTORS = ("left", "plane", "up")
_SMALL = 8  # zigzagged residuals below this are their own symbol
_SYMBOL_BASE = 64  # larger ones: 64 + 4 * (bit length - 2) + the two bits below the top bit


def _filled(q: np.ndarray, empty: np.ndarray) -> np.ndarray:
    """Each empty cell takes its left neighbour's (filled) value; 0 before a row's first return."""
    cols = np.arange(q.shape[1])[None, :]
    last = np.where(empty, -1, cols)
    np.maximum.accumulate(last, axis=1, out=last)
    taken = np.take_along_axis(q, np.maximum(last, 0), axis=1)
    return np.where(last >= 0, taken, 0)


def _neighbours(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    left = np.zeros_like(f)
    left[:, 1:] = f[:, :-1]
    up = np.zeros_like(f)
    up[1:] = f[:-1]
    upleft = np.zeros_like(f)
    upleft[1:, 1:] = f[:-1, :-1]
    return left, up, upleft


def _bit_length(u: np.ndarray) -> np.ndarray:
    """Bits needed for each non-negative integer (0 for 0); exact below 2^53 (frexp's
    exponent), far past any residual here."""
    return np.frexp(u.astype(np.float64))[1].astype(np.int64)


def _to_symbols(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zigzagged residuals -> (symbols uint8, extra bit counts, extra bits)."""
    k = _bit_length(u)
    big = u >= _SMALL
    extra = np.where(big, k - 3, 0)
    sym = np.where(big, _SYMBOL_BASE - 8 + 4 * k + ((u >> extra) & 3), u)  # 64 + 4 (k - 2) + top2
    low = u & ((np.int64(1) << extra) - 1)
    return sym.astype(np.uint8), extra, low


def _from_symbols(sym: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symbols -> (value without its low bits, extra bit counts)."""
    s = sym.astype(np.int64)
    big = s >= _SYMBOL_BASE
    if (s[~big] >= _SMALL).any():
        raise CodecError("range image holds an invalid residual symbol")
    t = s - _SYMBOL_BASE
    k = t // 4 + 2
    if big.any() and ((k[big] < 4).any() or (k[big] > 40).any()):
        raise CodecError("range image holds an invalid residual symbol")
    extra = np.where(big, k - 3, 0)
    head = np.where(big, (4 | (t & 3)) << extra, s)
    return head, extra


def _bit_positions(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every bit of every value: which value it belongs to and its shift (msb first)."""
    owner = np.repeat(np.arange(len(counts)), counts)
    start = np.cumsum(counts) - counts
    shift = counts[owner] - 1 - (np.arange(len(owner)) - start[owner])
    return owner, shift


def _pack_bits(values: np.ndarray, counts: np.ndarray) -> bytes:
    """Each value's ``count`` low bits, most significant first, packed end to end."""
    sel = np.flatnonzero(counts)
    owner, shift = _bit_positions(counts[sel])
    return np.packbits(((values[sel][owner] >> shift) & 1).astype(np.uint8)).tobytes()


def _unpack_bits(buf: bytes, counts: np.ndarray) -> np.ndarray:
    total = int(counts.sum())
    if len(buf) != (total + 7) // 8:
        raise CodecError(f"range image's residual bits are {len(buf)} bytes, {(total + 7) // 8} expected")
    flat = np.unpackbits(np.frombuffer(buf, np.uint8), count=total).astype(np.int64)
    sel = np.flatnonzero(counts)
    owner, shift = _bit_positions(counts[sel])
    values = np.zeros(len(counts), np.int64)
    values[sel] = np.bincount(owner, weights=(flat << shift).astype(np.float64), minlength=len(sel)).astype(
        np.int64
    )
    return values


def encode_ranges(q: np.ndarray, empty: np.ndarray, level: int) -> bytes:
    """(B, C) quantized ranges (int, >= 1 where filled) and the empty mask -> body."""
    beams, columns = q.shape
    # int32 arithmetic where the ranges allow it (all real ones at centimetre steps): half
    # the memory traffic of int64.
    wide = bool(q.size) and int(q.max()) >= 1 << 29
    f = _filled(q.astype(np.int64 if wide else np.int32), empty)
    left, up, upleft = _neighbours(f)
    res_left = f - left
    res_up = f - up
    res_plane = res_left - up + upleft
    residuals = (res_left, res_plane, res_up)  # as _PREDICTORS
    nblocks = -(-columns // BLOCK)
    pad = nblocks * BLOCK - columns
    filled = ~empty

    def block_cost(r: np.ndarray) -> np.ndarray:
        # About the bits a block's residuals take: their bit lengths, summed.
        c = np.frexp(np.abs(r).astype(np.float32))[1].astype(np.int16) * filled
        c = np.pad(c, ((0, 0), (0, pad))) if pad else c
        return c.reshape(beams, nblocks, BLOCK).sum(axis=2, dtype=np.int32)

    choice = np.argmin(np.stack([block_cost(r) for r in residuals]), axis=0).astype(np.uint8)  # (B, nblocks)
    per_cell = np.repeat(choice, BLOCK, axis=1)[:, :columns]
    r = np.where(per_cell == 0, res_left, np.where(per_cell == 1, res_plane, res_up))[filled].astype(np.int64)
    u = (r << 1) ^ (r >> 63)  # zigzag
    sym, counts, low = _to_symbols(u)
    bitmap = np.packbits(filled.reshape(-1)).tobytes()
    # Three zstd frames, not one: each gets Huffman tables fitted to its own bytes (about 4 %
    # smaller on real Ouster scans than one frame of all three).
    frames = [bits.compress(part, level) for part in (bitmap, choice.tobytes(), sym.tobytes())]
    return _LENGTHS.pack(*(len(f) for f in frames)) + b"".join(frames) + _pack_bits(low, counts)


def decode_ranges(body: bytes, beams: int, columns: int, count: int) -> np.ndarray:
    """Body -> (B, C) int64 quantized ranges, 0 in empty cells; every size checked."""
    if len(body) < _LENGTHS.size:
        raise CodecError("range image body is truncated")
    lengths = _LENGTHS.unpack_from(body, 0)
    if sum(lengths) > len(body) - _LENGTHS.size:
        raise CodecError(f"range image declares {sum(lengths)} bytes of frames, the body has {len(body)}")
    size = beams * columns
    nblocks = -(-columns // BLOCK)
    parts, off = [], _LENGTHS.size
    for n, expected in zip(lengths, ((size + 7) // 8, beams * nblocks, count), strict=True):
        parts.append(bits.decompress(body[off : off + n], expected))
        off += n
    filled = np.unpackbits(np.frombuffer(parts[0], np.uint8), count=size).astype(bool)
    if int(filled.sum()) != count:
        raise CodecError(f"range image marks {int(filled.sum())} cells filled, the header declares {count}")
    choice = np.frombuffer(parts[1], np.uint8).reshape(beams, nblocks)
    if (choice >= len(_PREDICTORS)).any():
        raise CodecError("range image names an unknown predictor")
    sym = np.frombuffer(parts[2], np.uint8)
    head, counts = _from_symbols(sym)
    u = head | _unpack_bits(body[off:], counts)
    r = (u >> 1) ^ -(u & 1)
    flat_res = np.zeros(size, np.int64)
    flat_res[filled] = r
    res = flat_res.reshape(beams, columns)
    valid = filled.reshape(beams, columns)
    mode = np.repeat(choice, BLOCK, axis=1)[:, :columns]
    # f[c] = f[c-1] + e[c] (left, plane and empty cells) or a reset to up[c] + r[c] (up): one
    # cumulative sum per row, restarted at each reset. Only the plane term needs the row above.
    reset = valid & (mode == 2)
    plane = valid & (mode == 1)
    base_e = np.where(valid & ~reset, res, 0)
    start = np.where(reset, np.arange(columns)[None, :], -1)
    np.maximum.accumulate(start, axis=1, out=start)
    has_reset = reset.any(axis=1)
    has_plane = plane.any(axis=1)
    f = np.zeros((beams, columns), np.int64)
    prev = np.zeros(columns, np.int64)
    up_step = np.zeros(columns, np.int64)
    for b in range(beams):
        e = base_e[b]
        if has_plane[b]:
            up_step[0] = prev[0]
            np.subtract(prev[1:], prev[:-1], out=up_step[1:])  # up - upleft
            e = e + plane[b] * up_step
        cs = f[b]
        np.cumsum(e, out=cs)
        if has_reset[b]:
            k = np.maximum(start[b], 0)
            cs += np.where(start[b] >= 0, prev[k] + res[b, k] - cs[k], 0)
        prev = cs
    q = np.where(valid, f, 0)
    if count and ((q[valid] <= 0).any() or (q[valid] >= 1 << 32).any()):
        raise CodecError("range image has a filled cell out of range (at or below 0, or past 2^32 steps)")
    return q
