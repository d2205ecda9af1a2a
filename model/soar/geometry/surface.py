"""A compact surface layer of a map's scene: one plane per occupied voxel, for refinement.

The cell head's offsets put a pose within a metre or two; a few point-to-plane steps
against the scene's surfaces bring it to decimetres. The layer holds, per occupied voxel
of the training flights' points (world frame, relative to the scene centre), the voxel's
integer index, the centroid inside it and the normal of the points around it (the
smallest eigenvector of the 3x3x3-voxel neighbourhood's scatter), all quantised: 6 + 3 +
3 bytes a voxel, compressed in ``surface.npz``. Lookup is a binary search over sorted
int64 keys, or for refinement a hash table of them (``key_table``). Loaded with a cache key,
the decoded arrays are memory-mapped from a cache shared by the processes that serve the map
(``soar.geometry.surface_cache``).
"""

from __future__ import annotations

import io
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soar.geometry import surface_cache
from soar.jit import njit
from soar.package import sha256_file

KEY_BITS = 21  # per axis: +-1,048 km at 1 m voxels
_OFFSET = 1 << (KEY_BITS - 1)
FACES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])


def voxel_keys(ijk: np.ndarray) -> np.ndarray:
    u = (ijk + _OFFSET).astype(np.int64)
    return (u[:, 0] << (2 * KEY_BITS)) | (u[:, 1] << KEY_BITS) | u[:, 2]


def _index_of(keys: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Index of each key ``k`` in the sorted ``keys``, -1 where absent."""
    pos = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
    return np.where(keys[pos] == k, pos, -1)


HASH = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: the golden ratio's 64-bit fraction


@njit
def hash_slot(key: int, shift: int) -> np.int64:
    # In uint64 the product wraps as the hash wants; back in int64 before any mixed arithmetic
    # (numba makes int64 with uint64 a float).
    return np.int64((np.uint64(key) * HASH) >> np.uint64(shift))


@njit
def _build_table(keys: np.ndarray, bits: int) -> tuple[np.ndarray, np.ndarray]:
    slot_key = np.full(1 << bits, -1, dtype=np.int64)
    slot_idx = np.full(1 << bits, -1, dtype=np.int32)
    mask = (1 << bits) - 1
    for i in range(len(keys)):
        j = hash_slot(keys[i], 64 - bits)
        while slot_key[j] != -1:  # linear probing; the table is at most half full
            j = (j + 1) & mask
        slot_key[j], slot_idx[j] = keys[i], i
    return slot_key, slot_idx


@dataclass
class SurfaceLayer:
    voxel: float
    ijk: np.ndarray  # (V, 3) int32 voxel indices, sorted by key
    keys: np.ndarray  # (V,) int64 sorted
    centroid: np.ndarray  # (V, 3) float32, relative to the scene centre
    normal: np.ndarray  # (V, 3) float32 unit
    planarity: np.ndarray  # (V,) float32 in [0, 1]: 1 = a clean plane

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def face_neighbours(self) -> np.ndarray:
        """(V, 6) index of each voxel's six face neighbours (-1 where empty), built on first use."""
        cached = getattr(self, "_faces", None)
        if cached is None:
            cached = np.full((len(self.keys), 6), -1, dtype=np.int32)
            for j, off in enumerate(FACES):
                cached[:, j] = _index_of(self.keys, voxel_keys(self.ijk.astype(np.int64) + off))
            self._faces = cached
        return cached

    @property
    def key_table(self) -> tuple[np.ndarray, np.ndarray, int]:
        """(slot keys, -1 where empty; slot voxel index; hash shift): an open-addressing table of
        the keys, built on first use, so a lookup costs a probe or two instead of a binary search
        whose first steps miss the cache (``soar.pose.refine``)."""
        cached = getattr(self, "_table", None)
        if cached is None:
            bits = max(4, int(np.ceil(np.log2(max(len(self.keys), 1) * 2))))
            cached = (*_build_table(self.keys, bits), 64 - bits)
            self._table = cached
        return cached

    def lookup(self, points: np.ndarray) -> np.ndarray:
        """Index of the voxel holding each point (relative to the scene centre), -1 where empty."""
        return _index_of(self.keys, voxel_keys(np.floor(points / self.voxel).astype(np.int64)))

    def nbytes(self) -> int:
        buf = io.BytesIO()
        self.write(buf)
        return buf.tell()

    def write(self, f) -> None:
        frac = np.clip(np.round((self.centroid / self.voxel - self.ijk) * 255 - 127.5), -127, 127).astype(
            np.int8
        )
        np.savez_compressed(
            f,
            voxel=np.float64(self.voxel),
            ijk=self.ijk.astype(np.int32),
            frac=frac,
            normal=np.round(self.normal * 127).astype(np.int8),
            planarity=np.round(self.planarity * 255).astype(np.uint8),
        )

    def save(self, path: Path) -> Path:
        with open(path, "wb") as f:
            self.write(f)
        return Path(path)

    def arrays(self) -> dict[str, np.ndarray]:
        """The decoded arrays a cache entry holds (``surface_cache.ARRAYS``)."""
        return {
            "ijk": self.ijk,
            "keys": self.keys,
            "centroid": self.centroid,
            "normal": self.normal,
            "planarity": self.planarity,
            "faces": self.face_neighbours,
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, Any]) -> SurfaceLayer:
        """A layer over the given arrays; memory maps are viewed as plain arrays (same pages), since
        every result derived from an ``np.memmap`` would otherwise carry its slower subclass."""

        def plain(name: str) -> np.ndarray:
            a = arrays[name]
            return a.view(np.ndarray) if isinstance(a, np.memmap) else a

        layer = cls(
            float(arrays["voxel"]),
            plain("ijk"),
            plain("keys"),
            plain("centroid"),
            plain("normal"),
            plain("planarity"),
        )
        layer._faces = plain("faces")
        return layer

    @classmethod
    def load(cls, path: Path, cache: bool = False) -> SurfaceLayer:
        """The layer in ``path``; with ``cache`` memory-mapped from the cache under the file's own
        sha256 (never a manifest's claim: a file changed behind a package is decoded afresh),
        decoded and written there first when absent (in memory where the cache is off or read-only)."""
        root = surface_cache.cache_root() if cache else None
        if root is None:
            return cls.decode(path)
        cache_key = sha256_file(path)
        hit = surface_cache.read_entry(root, cache_key)
        if hit is None:
            layer = cls.decode(path)
            if not surface_cache.write_entry(root, cache_key, layer.voxel, layer.arrays()):
                return layer
            hit = surface_cache.read_entry(root, cache_key)
            if hit is None:
                return layer
        return cls.from_arrays(hit)

    @classmethod
    def decode(cls, path: Path) -> SurfaceLayer:
        """The layer decoded from ``surface.npz`` into memory."""
        try:
            with np.load(path, allow_pickle=False) as z:
                voxel = float(z["voxel"])
                ijk = z["ijk"].astype(np.int64)
                frac = z["frac"].astype(np.float32)
                normal = z["normal"].astype(np.float32) / 127.0
                planarity = z["planarity"].astype(np.float32) / 255.0
        except (KeyError, EOFError, zipfile.BadZipFile, zlib.error) as exc:  # truncated or foreign files
            raise ValueError(f"{path}: unreadable surface layer ({exc})") from None
        if ijk.ndim != 2 or ijk.shape[1] != 3 or len(frac) != len(ijk) or len(normal) != len(ijk):
            raise ValueError(f"{path}: malformed surface layer")
        keys = voxel_keys(ijk)
        if len(keys) > 1 and not (np.diff(keys) > 0).all():
            raise ValueError(f"{path}: surface keys are not sorted")
        centroid = ((ijk + (frac + 127.5) / 255.0) * voxel).astype(np.float32)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-6)
        return cls(voxel, ijk.astype(np.int32), keys, centroid, normal, planarity)


def build_surface(points: np.ndarray, voxel: float = 1.0, min_points: int = 2) -> SurfaceLayer:
    """The layer of a cloud (N, 3) relative to the scene centre (the training flights' points)."""
    pts = np.asarray(points, dtype=np.float64)
    ijk = np.floor(pts / voxel).astype(np.int64)
    keys = voxel_keys(ijk)
    uniq, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    keep = counts >= min_points
    # Moments per voxel: count, sum, sum of outer products (for the neighbourhood scatter).
    m1 = np.stack([np.bincount(inv, weights=pts[:, k], minlength=len(uniq)) for k in range(3)], axis=1)
    pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    m2 = np.stack(
        [np.bincount(inv, weights=pts[:, a] * pts[:, b], minlength=len(uniq)) for a, b in pairs], axis=1
    )
    uniq, counts, m1, m2 = uniq[keep], counts[keep].astype(np.float64), m1[keep], m2[keep]
    first = np.unique(inv, return_index=True)[1]
    vox_ijk = ijk[first][keep]
    n_s, s1, s2 = counts.copy(), m1.copy(), m2.copy()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if dx == dy == dz == 0:
                    continue
                pos = _index_of(uniq, voxel_keys(vox_ijk + np.array([dx, dy, dz])))
                hit = pos >= 0
                n_s[hit] += counts[pos[hit]]
                s1[hit] += m1[pos[hit]]
                s2[hit] += m2[pos[hit]]
    mean = s1 / n_s[:, None]
    cov = np.empty((len(uniq), 3, 3))
    for c, (a, b) in enumerate(pairs):
        cov[:, a, b] = cov[:, b, a] = s2[:, c] / n_s - mean[:, a] * mean[:, b]
    w, v = np.linalg.eigh(cov)
    normal = v[:, :, 0]
    planarity = np.clip(1.0 - w[:, 0] / np.maximum(w[:, 1], 1e-9), 0.0, 1.0)
    centroid = m1 / counts[:, None]
    return SurfaceLayer(
        voxel=float(voxel),
        ijk=vox_ijk.astype(np.int32),
        keys=uniq,
        centroid=centroid.astype(np.float32),
        normal=normal.astype(np.float32),
        planarity=planarity.astype(np.float32),
    )
