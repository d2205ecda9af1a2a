"""What every scan encoding shares: the decoded-scan type, its error, zigzag, byte planes and
bounded zstd.

Kept below ``codec`` so that the encodings in other modules (the sensor range image, the
PointCloud2 payload) use the same checked decompression and answer the same ``DecodedScan``
without importing ``codec`` (which dispatches to them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import zstandard


class CodecError(ValueError):
    """A payload that cannot be encoded or decoded; the message says why."""


@dataclass(frozen=True)
class DecodedScan:
    """A decoded scan: points (N, 3) float32 in the sensor frame and, where the payload
    carries them, each point's time in seconds within the sweep (N,) float32 (and, from a
    sensor range image, its reflectivity (N,) uint8)."""

    points: np.ndarray
    times: np.ndarray | None = None
    reflectivity: np.ndarray | None = None


def zigzag(d: np.ndarray) -> np.ndarray:
    """int32 -> uint32 so that small negative deltas become small numbers too."""
    d = d.astype(np.int32, copy=False)
    return ((d << 1) ^ (d >> 31)).view(np.uint32)


def unzigzag(u: np.ndarray) -> np.ndarray:
    u = u.astype(np.uint32, copy=False)
    return ((u >> 1) ^ (-(u & 1).astype(np.int64)).astype(np.uint32)).view(np.int32)


def shuffle(a: np.ndarray) -> bytes:
    """Byte planes: all first bytes, then all second bytes, ... (little-endian)."""
    a = np.ascontiguousarray(a)
    return a.view(np.uint8).reshape(a.size, a.itemsize).T.tobytes()


def unshuffle(buf: bytes, dtype: np.dtype, count: int) -> np.ndarray:
    itemsize = np.dtype(dtype).itemsize
    planes = np.frombuffer(buf, dtype=np.uint8).reshape(itemsize, count)
    return np.ascontiguousarray(planes.T).view(dtype).reshape(count)


def differences(q: np.ndarray, order: int) -> np.ndarray:
    """First or second differences along axis 0, the first rows kept as they are."""
    d = q.astype(np.int64)
    for _ in range(order):
        d = np.diff(d, axis=0, prepend=np.zeros((1, *d.shape[1:]), np.int64))
    return d


def wrap_int32(v: np.ndarray) -> np.ndarray:
    """int64 -> int32 modulo 2^32: residuals stay lossless whatever their spread."""
    return ((v + 2**31) % 2**32 - 2**31).astype(np.int32)


def compress(data: bytes, level: int) -> bytes:
    if not -7 <= int(level) <= 22:
        raise CodecError(f"zstd level must be in [-7, 22], got {level}")
    # write_content_size lets the decoder check the frame's declared size before inflating it.
    return zstandard.ZstdCompressor(level=int(level), write_content_size=True).compress(data)


def decompress(body: bytes, expected: int) -> bytes:
    """Inflate one zstd frame that must declare exactly ``expected`` bytes."""
    try:
        declared = zstandard.frame_content_size(body)
    except zstandard.ZstdError as exc:
        raise CodecError(f"body is not a zstd frame: {exc}") from exc
    if declared < 0:
        raise CodecError("zstd frame does not declare its size; refused unbounded decompression")
    if declared != expected:
        raise CodecError(f"zstd frame declares {declared} bytes, the header implies {expected}")
    dobj = zstandard.ZstdDecompressor().decompressobj(write_size=max(expected, 1))
    try:
        # Bounded by the size checked above: libzstd stops a frame that inflates past its
        # declared content size ("destination buffer is too small").
        out = dobj.decompress(body)
    except zstandard.ZstdError as exc:
        raise CodecError(f"corrupt zstd body: {exc}") from exc
    if len(out) != expected or not dobj.eof:
        raise CodecError(f"zstd body is truncated: {len(out)} of {expected} bytes")
    if dobj.unused_data:
        raise CodecError(f"{len(dobj.unused_data)} bytes of trailing data after the zstd frame")
    return out
