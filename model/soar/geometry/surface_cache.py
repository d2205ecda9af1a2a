"""A surface layer's decoded arrays on disk, memory-mapped by every process that serves the map.

``surface.npz`` is compact (12 bytes a voxel, compressed) but must be decoded to be used:
keys, centroids, normals, planarity and the face-neighbour table take about 72 bytes a voxel
in memory, some 250 MB for a kilometre-square scene at 1 m voxels, in every replica and for
every cached tile. A query touches only the few thousand voxels under its scan, so the decoded
arrays are written once as ``.npy`` files and then memory-mapped read-only: the kernel pages
in what queries touch and shares those pages between the processes on a node.

The cache is keyed by the layer file's own sha256 (hashed at load: some 20 ms for 20 MB), so
a new map version never reads another's arrays and a file changed in place is decoded
again, and it lives outside the map store (which may be read-only):
``$SOAR_CACHE_DIR/surface/<sha256>/``, by default ``$XDG_CACHE_HOME/soar`` or ``~/.cache/soar``.
``SOAR_CACHE_DIR=off`` (or a directory that cannot be written) keeps the layer in memory.
A cache entry is written to a hidden sibling directory and renamed into place, so replicas
that start together never read a half-written entry.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

ARRAYS = ("ijk", "keys", "centroid", "normal", "planarity", "faces")
FORMAT = "1"  # bump when the arrays or their dtypes change


def cache_root() -> Path | None:
    """Where decoded layers live, or None when caching is off."""
    env = os.environ.get("SOAR_CACHE_DIR", "").strip()
    if env.lower() in ("off", "0", "none"):
        return None
    if env:
        return Path(env) / "surface"
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    if xdg:
        return Path(xdg) / "soar" / "surface"
    home = os.path.expanduser("~")
    if home.startswith("~") or home == "/":  # a user with no home (an image's numeric uid): off
        return None
    return Path(home) / ".cache" / "soar" / "surface"


def entry_dir(root: Path, key: str) -> Path:
    if not key or any(c not in "0123456789abcdef" for c in key.lower()):
        raise ValueError(f"surface cache key must be a hex digest, got {key!r}")
    return root / f"{key.lower()}-v{FORMAT}"


def read_entry(root: Path, key: str) -> dict[str, Any] | None:
    """The memory-mapped arrays and voxel size of a cached layer, or None where absent or damaged."""
    entry = entry_dir(root, key)
    if not (entry / "voxel.txt").is_file():
        return None
    try:
        arrays: dict[str, Any] = {name: np.load(entry / f"{name}.npy", mmap_mode="r") for name in ARRAYS}
        arrays["voxel"] = float((entry / "voxel.txt").read_text())
    except (OSError, ValueError) as exc:  # a damaged entry is rebuilt, never served
        log.warning("surface cache entry %s is unreadable (%s): decoding the layer again", entry.name, exc)
        return None
    n = len(arrays["keys"])
    if any(len(arrays[name]) != n for name in ARRAYS):
        log.warning("surface cache entry %s has arrays of different lengths: decoding again", entry.name)
        return None
    return arrays


def write_entry(root: Path, key: str, voxel: float, arrays: dict[str, np.ndarray]) -> bool:
    """Store the decoded arrays under ``key``; False (and a log line) where the cache cannot be written."""
    entry = entry_dir(root, key)
    try:
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{entry.name}.", dir=root))
    except OSError as exc:
        log.info("surface cache %s is not writable (%s): the layer stays in memory", root, exc)
        return False
    try:
        for name in ARRAYS:
            np.save(tmp / f"{name}.npy", np.ascontiguousarray(arrays[name]))
        (tmp / "voxel.txt").write_text(repr(float(voxel)))  # last: its presence marks a whole entry
        if entry.is_dir() and read_entry(root, key) is None:
            shutil.rmtree(entry, ignore_errors=True)  # a damaged entry makes way for this one
        os.replace(tmp, entry)
    except OSError as exc:
        # Another process renamed its entry into place first (ENOTEMPTY), or the disk is full.
        shutil.rmtree(tmp, ignore_errors=True)
        if not (entry / "voxel.txt").is_file():
            log.info("surface cache entry %s not written (%s): the layer stays in memory", entry.name, exc)
            return False
    return True
