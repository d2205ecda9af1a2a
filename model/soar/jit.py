"""The route's compiled loops: numba's ``njit`` with the settings every kernel shares.

numba (a PyPI wheel, no compiler at install) turns the loops over a few thousand points that
numpy ran as many whole-array passes into one pass each. ``nogil``: two service workers use two
cores. No fastmath: the float operations stay in the order written, so results do not depend on
the CPU's vector width. ``cache``: compiled code goes beside the sources or under
``NUMBA_CACHE_DIR``; where neither is writable the kernels compile at the warm-up query.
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
