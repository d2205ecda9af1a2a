"""Real map packages for tests and local experiments, without torch.

``make_tiny_map`` writes the bundled demo map (a trained cell map, 5 MB) into a store under
a new id and version through the real package writer (checksums, atomic rename), so service
and client tests exercise the same loader, descriptors, inference, solver and refinement as
production. The limits are lowered so that tests may send small scans.
"""

from __future__ import annotations

from pathlib import Path

from soar.assets import demo_map_dir
from soar.package import list_versions, read_manifest, write_map_package

TINY_LIMITS = {"min_points": 50, "max_points": 200_000}


def make_tiny_map(store: Path, map_id: str = "tiny", version: str | None = None) -> Path:
    """Write the demo cell map into ``store/map_id/<version>``; returns its directory."""
    src = demo_map_dir() / list_versions(demo_map_dir().parent, demo_map_dir().name)[-1]
    manifest = read_manifest(src)
    manifest["map_id"] = map_id
    manifest["limits"] = dict(manifest.get("limits", {}), **TINY_LIMITS)
    extra = {name: src / name for name in manifest.get("files", {})}
    manifest.pop("files", None)
    return write_map_package(
        Path(store), manifest, src / manifest["model"]["file"], version=version, extra_files=extra
    )
