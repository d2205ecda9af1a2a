"""The route's compiled loops: numba's ``njit`` with the settings every kernel shares.

Why numba (measured in docs/design.md): the descriptors, RANSAC scoring and refinement are loops
over a few thousand points that numpy can only run as many whole-array passes with temporaries;
compiled, each is one pass. numba is a wheel on PyPI (no compiler at install time), and its
kernels are plain Python that reads like the numpy it replaced.

- ``nogil``: the service runs localizations on worker threads; a kernel releases the GIL so two
  workers use two cores.
- no ``fastmath``: the same float operations in the same order as written, so the results do not
  depend on the CPU's vector width (the tests run with numpy's SIMD narrowed too).
- ``cache``: compiled code is written beside the sources, or under ``NUMBA_CACHE_DIR``; where
  neither is writable (a read-only image without that variable) the kernels compile on first
  use instead, which the map's warm-up query pays.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numba


def _cache_writable() -> bool:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return True
    here = Path(__file__).resolve().parent / "__pycache__"
    try:
        here.mkdir(exist_ok=True)
        with tempfile.TemporaryFile(dir=here):
            return True
    except OSError:
        return False


CACHE = _cache_writable()


def njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit`` with the route's settings (see the module's docstring)."""
    return numba.njit(cache=CACHE, nogil=True, fastmath=False, error_model="numpy")(fn)
