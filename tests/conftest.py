"""Settings every test process shares."""

from __future__ import annotations

import os
import tempfile

# Maps loaded by the tests keep their decoded surface layers in a cache of this run, never in the
# user's ~/.cache (soar.geometry.surface_cache); subprocesses the tests start inherit it.
os.environ.setdefault("SOAR_CACHE_DIR", tempfile.mkdtemp(prefix="soar-test-cache-"))
