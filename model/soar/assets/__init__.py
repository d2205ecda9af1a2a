"""Bundled data: the demo map store and a handful of held-out demo scans.

The demo map is trained by the project's own code (see docs/demo-map.md for the command);
it is the built-in default of `make demo`, `soar localize` and `soar serve`.
"""

from __future__ import annotations

from pathlib import Path

ASSETS = Path(__file__).resolve().parent
DEMO_MAP_ID = "demo"


def maps_store_dir() -> Path:
    """The bundled map store (``<map_id>/<version>/``)."""
    return ASSETS / "maps"


def demo_map_dir() -> Path:
    """The bundled demo map (its directory of versions)."""
    return maps_store_dir() / DEMO_MAP_ID


def demo_scans_dir() -> Path:
    """Held-out test scans of the demo scene, in the native sequence layout."""
    return ASSETS / "demo_scans"
