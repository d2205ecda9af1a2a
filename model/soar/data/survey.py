"""Real geometry: a scene from an airborne LiDAR survey tile (LAS/LAZ, PLY or PCD).

The tile's points become a digital surface model (the highest return per cell, at 0.5 m
where the survey is dense enough for it, else 1 m), its empty cells filled from their
nearest measured neighbour and isolated spikes (birds, noise returns) clipped, and the DSM
becomes a heightfield mesh. Flights are the benchmark's own routes over it, their altitude
datum raised where needed so that even the lowest leg clears the tallest structure by
``CLEARANCE_M``. LAS/LAZ are read with laspy (+ lazrs for LAZ); units in feet are detected
from the file's coordinate system (GeoTIFF keys or WKT) or given with ``units``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soar.data.base import DatasetError

FOOT = 0.3048
US_SURVEY_FOOT = 1200.0 / 3937.0
CLEARANCE_M = 12.0  # the lowest flight altitude (40 m above the datum) clears the top by this
NOISE_CLASSES = (7, 18)  # ASPRS low / high noise
MIN_ALTITUDE = 40.0  # the flights' lowest altitude above their datum (soar.data.flights)


@dataclass
class SurveyCloud:
    points: np.ndarray  # (N, 3) float64 metres, centred: x, y about the tile centre, z as surveyed
    origin: np.ndarray  # (3,) what was subtracted (the tile's centre; z 0)
    units: str  # "m" | "ft" | "us-ft"
    source: str


def _las_units(las: Any) -> str:
    """'m', 'ft' or 'us-ft' from a LAS file's GeoTIFF keys or WKT (metres if it says nothing)."""
    for vlr in las.header.vlrs:
        keys = getattr(vlr, "geo_keys", None)
        if keys:
            for key in keys:
                # ProjLinearUnitsGeoKey (3076) / VerticalUnitsGeoKey (4099): 9002 foot, 9003 US survey foot.
                if key.id in (3076, 4099) and key.value_offset in (9002, 9003):
                    return "ft" if key.value_offset == 9002 else "us-ft"
        wkt = getattr(vlr, "string", None)
        if isinstance(wkt, bytes):
            wkt = wkt.decode("ascii", "replace")
        if isinstance(wkt, str):
            low = wkt.lower()
            if "us survey foot" in low or "foot_us" in low or "ftus" in low:
                return "us-ft"
            if "foot" in low or "feet" in low:
                return "ft"
    return "m"


def read_survey(path: str | Path, units: str = "auto") -> SurveyCloud:
    """The points of a survey tile in metres, centred horizontally on the tile."""
    path = Path(path)
    if units not in ("auto", "m", "ft", "us-ft"):
        raise ValueError(f"units must be auto, m, ft or us-ft, got {units!r}")
    if not path.is_file():
        raise DatasetError(f"{path}: no such survey file")
    suffix = path.suffix.lower()
    if suffix in (".las", ".laz"):
        try:
            import laspy
        except ImportError as exc:  # an optional extra
            raise DatasetError("reading LAS/LAZ needs laspy and lazrs: pip install 'soar[survey]'") from exc
        try:
            las = laspy.read(str(path))
        except Exception as exc:  # laspy raises its own types (LaspyException, lazrs errors)
            raise DatasetError(f"{path}: cannot read the survey ({exc})") from None
        pts = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
        cls = np.asarray(las.classification) if "classification" in las.point_format.dimension_names else None
        if cls is not None:
            pts = pts[~np.isin(cls, NOISE_CLASSES)]
        found = _las_units(las) if units == "auto" else units
    elif suffix in (".ply", ".pcd"):
        from soar_client.pointfiles import PointFileError, read_points

        try:
            pts = read_points(path).astype(np.float64)
        except PointFileError as exc:
            raise DatasetError(f"{path}: {exc}") from None
        found = "m" if units == "auto" else units
    else:
        raise DatasetError(f"{path}: a survey must be .las, .laz, .ply or .pcd")
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 100:
        raise DatasetError(f"{path}: {len(pts)} points is too few for a survey tile")
    pts *= {"m": 1.0, "ft": FOOT, "us-ft": US_SURVEY_FOOT}[found]
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    origin = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    return SurveyCloud(pts - origin, origin, found, str(path))


def dsm(
    points: np.ndarray, resolution: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(xs, ys, heights (len(ys), len(xs)), info) of the highest return per cell, holes filled."""
    from scipy import ndimage

    lo, hi = points[:, :2].min(0), points[:, :2].max(0)
    area = float(np.prod(np.maximum(hi - lo, 1.0)))
    density = len(points) / area
    if resolution is None:
        resolution = 0.5 if density >= 16 else 1.0  # >= 4 returns per 0.5 m cell on average
    xs = np.arange(lo[0], hi[0] + resolution, resolution)
    ys = np.arange(lo[1], hi[1] + resolution, resolution)
    ix = np.clip(((points[:, 0] - lo[0]) / resolution).round().astype(int), 0, len(xs) - 1)
    iy = np.clip(((points[:, 1] - lo[1]) / resolution).round().astype(int), 0, len(ys) - 1)
    z = np.full((len(ys), len(xs)), -np.inf)
    np.maximum.at(z, (iy, ix), points[:, 2])
    empty = ~np.isfinite(z)
    # Isolated spikes: a cell far above all its neighbours is no roof (roofs have neighbours).
    ring = np.ones((3, 3), bool)
    ring[1, 1] = False
    neigh = ndimage.maximum_filter(np.where(empty, -1e9, z), footprint=ring, mode="nearest")
    spikes = ~empty & (neigh > -1e8) & (z > neigh + 5.0)
    z[spikes] = neigh[spikes]
    holes = ~np.isfinite(z)
    if holes.all():
        raise DatasetError("the survey has no points to make a surface of")
    _, (ny, nx) = ndimage.distance_transform_edt(holes, return_indices=True)
    z = z[ny, nx]
    info = {
        "resolution_m": resolution,
        "density_pts_m2": round(density, 2),
        "holes_filled": round(float(holes.mean()), 4),
        "spikes_clipped": int(spikes.sum()),
        "cells": [len(ys), len(xs)],
    }
    return xs, ys, z, info


def survey_scene(path: str | Path, units: str = "auto", resolution: float | None = None, seed: int = 0):
    """A `Scene` (kind "survey") from a survey tile: its DSM mesh; extent = the tile's shorter side."""
    from soar.data.meshbuild import grid_mesh
    from soar.data.scenes import Scene

    cloud = read_survey(path, units)
    xs, ys, z, info = dsm(cloud.points, resolution)
    verts, faces = grid_mesh(xs, ys, z)
    extent = float(min(xs[-1] - xs[0], ys[-1] - ys[0]))
    if extent < 40.0:
        raise DatasetError(f"{path}: the tile is {extent:.0f} m across; flights need at least 40 m")
    half = extent / 2
    inner = np.ix_((ys >= -half) & (ys <= half), (xs >= -half) & (xs <= half))
    datum = float(np.median(z[inner]))
    top = float(z[inner].max())
    datum = max(datum, top + CLEARANCE_M - MIN_ALTITUDE)
    params = {
        "survey": Path(path).name,
        "units": cloud.units,
        "origin": cloud.origin.tolist(),
        "datum": datum,
        "top_m": top,
        **info,
    }
    return Scene(Path(path).stem, "survey", seed, extent, verts, faces, xs, ys, z, params)


def synth_survey(
    path: Path,
    out_root: Path,
    cfg: Any,
    *,
    units: str = "auto",
    resolution: float | None = None,
    on_frame: Callable[[], None] | None = None,
    sequences: tuple[str, ...] = ("01", "02", "03", "04"),
) -> dict:
    """`soar data synth --survey FILE`: the tile's scene under out_root/<tile name>, with flights."""
    from soar.data.flights import default_plans
    from soar.data.lidar import LidarSimulator
    from soar.data.sensor import preset
    from soar.data.synth import TEST, TRAIN, synth_sequence
    from soar_client.pointfiles import write_ply

    scene = survey_scene(path, units, resolution, cfg.seed)
    out = Path(out_root) / scene.name
    out.mkdir(parents=True, exist_ok=True)
    write_ply(out / "mesh.ply", scene.vertices, scene.faces)
    meta = scene.meta() | {
        "sequences": {"train": list(TRAIN), "test": list(TEST)},
        "ground_datum": scene.params["datum"],
    }
    (out / "scene.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    sensor = preset(cfg.preset)
    sim = LidarSimulator(scene.vertices, scene.faces, sensor)
    plans = default_plans(np.random.default_rng([cfg.seed, 99, 1]))
    points = {
        seq: synth_sequence(scene, sensor, plans[seq], seq, out, cfg, sim, on_frame) for seq in sequences
    }
    return {"scene": scene.name, "path": str(out), "triangles": len(scene.faces), "points": points}
