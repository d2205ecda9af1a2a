"""Giving a request's memory back to the system when it ends.

glibc raises its mmap threshold after large blocks are freed (up to 32 MB), so after one
big scan later arrays of tens of MB come from the heap, and a fragmented heap is never
returned: RSS stayed gigabytes high after a single request. A fixed threshold keeps large
numpy arrays in their own mappings (unmapped on free), and malloc_trim after big requests
returns what the heap still holds.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger("soar_service.memory")

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 1 << 20  # arrays of 1 MB and more (87k float32 xyz) get their own mapping
TRIM_THRESHOLD_BYTES = 16 << 20
TRIM_AFTER_POINTS = 50_000  # trimming costs a few ms: only after scans that allocate a lot

_libc = None


def _glibc():
    global _libc
    if _libc is None:
        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _libc.malloc_trim  # noqa: B018  # musl and others have no malloc_trim
        except (OSError, AttributeError):
            _libc = False
    return _libc or None


def tune_malloc() -> bool:
    """Fix glibc's mmap and trim thresholds for this process; False where not glibc."""
    libc = _glibc()
    if libc is None:
        return False
    ok = bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    ok &= bool(libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    if not ok:
        log.warning("mallopt refused the thresholds; freed memory may stay resident")
    return ok


def trim() -> None:
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)
