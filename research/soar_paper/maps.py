"""A map package of the paper's network, for evaluation (never served).

The package format is ``soar.mappkg``'s; the network's graph takes the token geometry of
``soar_paper.geometry.preprocess`` and answers per-token scene coordinates, which
``soar.pose.solve_pose`` (or the Open3D reference) turns into a pose.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from soar.package import DEFAULT_LIMITS, MapError, list_versions, open_session, read_manifest
from soar.scan import ScanLimits, prepare_scan
from soar_paper.geometry import Correspondences, GeometryConfig, preprocess


class NetworkMap:
    """A loaded network package: ``predict(points)`` -> correspondences (the evaluation's predictor)."""

    def __init__(self, version_dir: Path, *, threads: int | None = None, verify: bool = True) -> None:
        self.path = Path(version_dir)
        self.manifest = read_manifest(self.path)
        if self.manifest.get("method", "network") == "cells":
            raise MapError(f"{self.path}: a cell map: evaluate it with `soar eval --map ...`")
        self.session = open_session(self.path, self.manifest, threads=threads, verify=verify, optimize=True)
        self.input_names = [i.name for i in self.session.get_inputs()]
        try:
            self.geometry = GeometryConfig.from_dict(self.manifest["geometry"])
        except (TypeError, ValueError, KeyError) as exc:
            raise MapError(f"{self.path}: bad geometry parameters ({exc})") from None
        self.centre = np.asarray(self.manifest["scene_centre"], dtype=np.float64)
        self.limits = {**DEFAULT_LIMITS, **self.manifest["limits"]}

    @property
    def map_id(self) -> str:
        return str(self.manifest["map_id"])

    @property
    def version(self) -> str:
        return str(self.manifest["version"])

    def predict(self, points: np.ndarray) -> Correspondences:
        """Scan (sensor frame) -> token positions and their predicted world coordinates."""
        limits = ScanLimits(int(self.limits["min_points"]), int(self.limits["max_points"]))
        geo = preprocess(prepare_scan(points, limits).points, self.geometry)
        arrays = geo.as_arrays()
        feeds = {name: arrays[name] for name in self.input_names}
        (offsets,) = self.session.run(["offsets"], feeds)
        dst = offsets.astype(np.float64) + self.centre
        return Correspondences(src=np.asarray(geo.coarse_xyz, dtype=np.float64), dst=dst)


def open_network_map(path: Path, **kwargs: Any) -> NetworkMap:
    """A version directory, or a map directory (its newest version)."""
    path = Path(path)
    if (path / "manifest.json").is_file():
        return NetworkMap(path, **kwargs)
    versions = list_versions(path.parent, path.name)
    if not versions:
        raise MapError(f"{path}: no map versions")
    return NetworkMap(path / versions[-1], **kwargs)
