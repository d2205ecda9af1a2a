"""Seeded synthetic scenes with the character of the four UAVLoc scenes.

`lab` (laboratory park: large halls, parking lots, lawns), `campus` (a grid of roads, big
buildings, tree-lined avenues, a sports field), `town` (rural houses with gabled and hipped
roofs, walls, gardens, winding lanes, more relief) and `road` (highways crossing on
embankments and a bridge, loop ramps, few vertical structures).

Every scene is placed at random from its seed, so no two places look alike: scene coordinate
regression has to tell places apart from local geometry alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from soar.data import meshbuild as mb

KINDS = ("lab", "campus", "town", "road")
GRID_STEP = 2.5  # terrain vertex spacing (m): relief and road cuts need no finer grid


@dataclass
class Road:
    """A road centre line with its half width; `heights` None = follow the terrain."""

    xy: np.ndarray  # (K, 2)
    half_width: float
    heights: np.ndarray | None = None
    kerb: bool = True


@dataclass
class Scene:
    name: str
    kind: str
    seed: int
    extent: float
    vertices: np.ndarray  # (V, 3) float64 world
    faces: np.ndarray  # (T, 3) int32
    ground_xs: np.ndarray  # terrain grid axes and heights, for flights and plots
    ground_ys: np.ndarray
    ground_z: np.ndarray  # (len(ys), len(xs))
    params: dict = field(default_factory=dict)
    # Object of every face and (tag, group) per object id (MeshBuilder.begin): what a changed
    # world moves, removes or reshapes. Empty for meshes without objects (a survey's DSM).
    face_object: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    objects: list = field(default_factory=list)

    def ground_height(self, xy: np.ndarray) -> np.ndarray:
        """Terrain height (bilinear) at (N, 2) positions, clamped to the grid."""
        return _bilinear(self.ground_xs, self.ground_ys, self.ground_z, np.atleast_2d(xy))

    def meta(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "seed": self.seed,
            "extent": self.extent,
            "triangles": len(self.faces),
            "vertices": len(self.vertices),
            "bounds_min": self.vertices.min(axis=0).round(3).tolist(),
            "bounds_max": self.vertices.max(axis=0).round(3).tolist(),
            "frame": "local ENU metres, origin at the scene centre",
            "generator": self.params,
        }


def _bilinear(xs: np.ndarray, ys: np.ndarray, z: np.ndarray, xy: np.ndarray) -> np.ndarray:
    fx = np.clip((xy[:, 0] - xs[0]) / (xs[1] - xs[0]), 0, len(xs) - 1.001)
    fy = np.clip((xy[:, 1] - ys[0]) / (ys[1] - ys[0]), 0, len(ys) - 1.001)
    i, j = fy.astype(int), fx.astype(int)
    u, v = fx - j, fy - i
    return (
        z[i, j] * (1 - u) * (1 - v)
        + z[i, j + 1] * u * (1 - v)
        + z[i + 1, j] * (1 - u) * v
        + z[i + 1, j + 1] * u * v
    )


def _relief(rng: np.random.Generator, gx: np.ndarray, gy: np.ndarray, amplitude: float) -> np.ndarray:
    """Sum of random plane waves with wavelengths 50-400 m: smooth hills without repetition."""
    h = np.zeros_like(gx)
    for _ in range(12):
        wavelength = rng.uniform(50, 400)
        ang = rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / wavelength
        h += (
            rng.uniform(0.3, 1.0)
            * (wavelength / 400)
            * np.cos(k * (np.cos(ang) * gx + np.sin(ang) * gy) + rng.uniform(0, 2 * np.pi))
        )
    return h * amplitude / (np.abs(h).max() + 1e-9)


def _smooth_polyline(
    rng: np.random.Generator, a: np.ndarray, b: np.ndarray, wiggle: float, step: float = 8.0
) -> np.ndarray:
    """A polyline from a to b with smooth random lateral deviation (amplitude `wiggle` m)."""
    length = float(np.linalg.norm(b - a))
    n = max(int(length / step), 2)
    t = np.linspace(0, 1, n)
    d = (b - a) / max(length, 1e-9)
    normal = np.array([-d[1], d[0]])
    off = np.zeros(n)
    for k in range(1, 4):
        off += rng.normal(0, wiggle / k) * np.sin(np.pi * k * t + rng.uniform(0, np.pi)) * np.sin(np.pi * t)
    return a + np.outer(t, b - a) + np.outer(off, normal)


def _arc(centre: np.ndarray, radius: float, a0: float, a1: float, step: float = 6.0) -> np.ndarray:
    n = max(int(abs(a1 - a0) * radius / step), 3)
    ang = np.linspace(a0, a1, n)
    return centre + radius * np.column_stack([np.cos(ang), np.sin(ang)])


def _polyline_distance(pts: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of (N,2) points to a polyline and the arc-length fraction index of the nearest point."""
    a, b = line[:-1], line[1:]
    ab = b - a
    denom = np.maximum((ab**2).sum(1), 1e-12)
    best_d = np.full(len(pts), np.inf)
    best_s = np.zeros(len(pts))
    for start in range(0, len(pts), 8192):  # chunks bound the (N, segments) temporaries
        p = pts[start : start + 8192, None, :]
        t = np.clip(((p - a) * ab).sum(-1) / denom, 0, 1)
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
        k = d.argmin(1)
        rows = np.arange(len(k))
        best_d[start : start + 8192] = d[rows, k]
        best_s[start : start + 8192] = k + t[rows, k]
    return best_d, best_s


class _Layout:
    """Occupancy bookkeeping so buildings, trees and clutter do not overlap roads or each other."""

    def __init__(self, extent: float, roads: list[Road]):
        self.half = extent / 2
        self.roads = roads
        self.discs: list[tuple[float, float, float]] = []

    def road_clearance(self, xy: np.ndarray) -> float:
        best = np.inf
        for r in self.roads:
            d, _ = _polyline_distance(np.atleast_2d(xy), r.xy)
            best = min(best, float(d.min()) - r.half_width)
        return best

    def free(self, x: float, y: float, radius: float, road_margin: float = 3.0, margin: float = 8.0) -> bool:
        if abs(x) > self.half - margin or abs(y) > self.half - margin:
            return False
        for cx, cy, cr in self.discs:
            if (x - cx) ** 2 + (y - cy) ** 2 < (radius + cr) ** 2:
                return False
        return self.road_clearance(np.array([x, y])) > radius + road_margin

    def take(self, x: float, y: float, radius: float) -> None:
        self.discs.append((x, y, radius))


def _carve_roads(gx, gy, gz, roads: list[Road], recess: float = 0.12, slope: float = 0.5) -> np.ndarray:
    """Set the terrain to each road's height inside its width and blend embankments/cuts outside."""
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    z = gz.ravel().copy()
    for road in roads:
        d, s = _polyline_distance(pts, road.xy)
        if road.heights is None:
            continue
        hr = np.interp(s, np.arange(len(road.heights)), road.heights)
        dz = np.abs(z - hr)
        reach = road.half_width + 1.5 + dz / slope
        inside = d <= road.half_width
        band = (~inside) & (d < reach)
        t = np.clip((d[band] - road.half_width) / (reach[band] - road.half_width), 0, 1)
        t = t * t * (3 - 2 * t)
        z[band] = hr[band] + (z[band] - hr[band]) * t
        z[inside] = hr[inside] - recess
    return z.reshape(gz.shape)


def _clipped_roads(kind: str, rng: np.random.Generator, half: float, limit: float) -> list[Road]:
    """The scene's roads clipped to ``limit``; a grid road wholly outside a small extent is dropped
    (the road kind keeps its highways in their order: its profiles index them)."""
    roads = [_clip_road(r, limit) for r in _roads_for(kind, rng, half)]
    return roads if kind == "road" else [r for r in roads if len(r.xy) >= 2]


def _road_profile(road: Road, height_fn, smooth: int = 5) -> np.ndarray:
    """Terrain heights along a road, smoothed so the road does not follow every bump."""
    h = height_fn(road.xy)
    kernel = np.ones(2 * smooth + 1) / (2 * smooth + 1)
    padded = np.pad(h, smooth, mode="edge")
    return np.convolve(padded, kernel, mode="valid")


def _add_kerbs(builder: mb.MeshBuilder, road: Road, height_fn) -> None:
    """Thin kerb stones along both road edges: small steps that mark roads in the point cloud."""
    xy = road.xy
    d = np.gradient(xy, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    n = np.column_stack([-d[:, 1], d[:, 0]])
    builder.begin("kerb")
    for side in (-1.0, 1.0):
        edge = xy + side * n * (road.half_width + 0.15)
        z = (road.heights if road.heights is not None else height_fn(edge)) - 0.12
        for k in range(0, len(edge) - 1):
            mid = (edge[k] + edge[k + 1]) / 2
            seg = edge[k + 1] - edge[k]
            length = float(np.linalg.norm(seg))
            if length < 0.5:
                continue
            zk = float((z[k] + z[k + 1]) / 2)
            builder.add(
                *mb.box(mid[0], mid[1], length, 0.3, float(np.arctan2(seg[1], seg[0])), zk - 0.3, zk + 0.27)
            )


# --------------------------------------------------------------------------- objects


def _add_building(builder, layout, rng, height_fn, size_range, height_range, roof_weights, lshape_p) -> bool:
    half = layout.half
    length, width = rng.uniform(*size_range), rng.uniform(*size_range)
    length, width = max(length, width), min(length, width)
    x, y = rng.uniform(-half, half, 2)
    yaw = rng.uniform(0, np.pi)
    radius = 0.5 * np.hypot(length, width)
    lshape = rng.random() < lshape_p
    if lshape:
        radius *= 1.35
    if not layout.free(x, y, radius):
        return False
    layout.take(x, y, radius)
    builder.begin("building")
    parts = [(x, y, length, width, yaw)]
    if lshape:
        # A wing at one end, perpendicular to the main block.
        wl, ww = rng.uniform(0.5, 0.9) * length, rng.uniform(0.5, 0.8) * width
        end = rng.choice([-1, 1])
        u = np.array([np.cos(yaw), np.sin(yaw)])
        v = np.array([-u[1], u[0]])
        c = (
            np.array([x, y])
            + u * end * (length / 2 - ww / 2)
            + v * rng.choice([-1, 1]) * (width / 2 + wl / 2 - 0.5)
        )
        parts.append((c[0], c[1], wl, ww, yaw + np.pi / 2))
    height = rng.uniform(*height_range)
    roof = rng.choice(["flat", "gabled", "hipped"], p=roof_weights)
    for px, py, pl, pw, pyaw in parts:
        corners = mb.footprint_corners(px, py, pl, pw, pyaw)
        g = height_fn(corners)
        z0, z_eave = float(g.min()) - 0.5, float(g.max()) + height
        builder.add(*mb.box(px, py, pl, pw, pyaw, z0, z_eave))
        rise = rng.uniform(0.25, 0.45) * pw
        if roof == "gabled":
            builder.add(*mb.gable_roof(px, py, pl, pw, pyaw, z_eave, rise))
        elif roof == "hipped":
            builder.add(*mb.hipped_roof(px, py, pl, pw, pyaw, z_eave, rise))
        elif rng.random() < 0.6:  # flat roof: parapet or a rooftop plant room
            builder.add(
                *mb.box(px + rng.uniform(-0.2, 0.2) * pl, py, pl * 0.3, pw * 0.3, pyaw, z_eave, z_eave + 2.5)
            )
    return True


def _add_tree(builder, layout, rng, height_fn, x, y, conifer_p) -> bool:
    crown_r = rng.uniform(1.8, 4.5)
    if not layout.free(x, y, crown_r * 0.7, road_margin=0.5, margin=2.0):
        return False
    layout.take(x, y, crown_r * 0.7)
    g = float(height_fn(np.array([[x, y]]))[0])
    h = rng.uniform(5, 16)
    trunk = builder.begin("trunk")
    builder.add(*mb.cylinder(x, y, 0.25, g - 0.3, g + h * 0.45, sides=5))
    conifer = rng.random() < conifer_p
    builder.begin("conifer" if conifer else "crown", group=trunk)
    if conifer:
        builder.add(*mb.cone(x, y, crown_r * 0.8, g + h * 0.25, g + h, sides=7))
    else:
        rz = h * 0.35
        builder.add(*mb.ellipsoid(x, y, g + h - rz, crown_r, crown_r * rng.uniform(0.8, 1.2), rz))
    return True


def _scatter_trees(builder, layout, rng, height_fn, count, clusters, conifer_p) -> None:
    half = layout.half
    centres = rng.uniform(-half, half, (clusters, 2))
    spreads = rng.uniform(10, 40, clusters)
    placed = tries = 0
    while placed < count and tries < count * 6:
        tries += 1
        if rng.random() < 0.7:  # most trees in groves and parks, some solitary
            k = rng.integers(clusters)
            x, y = centres[k] + rng.normal(0, spreads[k], 2)
        else:
            x, y = rng.uniform(-half, half, 2)
        placed += _add_tree(builder, layout, rng, height_fn, x, y, conifer_p)


def _add_cars_along(builder, rng, road: Road, height_fn, density: float) -> None:
    xy = road.xy
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    n = rng.poisson(density * seg.sum() / 100)
    for _ in range(n):
        k = rng.integers(len(xy) - 1)
        t = rng.random()
        p = xy[k] + t * (xy[k + 1] - xy[k])
        d = (xy[k + 1] - xy[k]) / max(seg[k], 1e-9)
        lateral = rng.choice([-1, 1]) * road.half_width * 0.5
        p = p + lateral * np.array([-d[1], d[0]])
        yaw = float(np.arctan2(d[1], d[0]))
        z = float(road.heights[k] if road.heights is not None else height_fn(p[None])[0]) - 0.1
        _add_car(builder, rng, p[0], p[1], yaw, z)


def _add_car(builder, rng, x, y, yaw, z) -> None:
    length = rng.uniform(4.0, 5.2) if rng.random() < 0.85 else rng.uniform(7, 12)  # cars, some vans/trucks
    width = 1.8 if length < 6 else 2.5
    body = 0.8 if length < 6 else 2.5
    builder.begin("vehicle")
    builder.add(*mb.box(x, y, length, width, yaw, z + 0.3, z + 0.3 + body))
    if length < 6:
        builder.add(*mb.box(x, y, length * 0.5, width * 0.9, yaw, z + 1.1, z + 1.5))


def _parking_lot(builder, layout, rng, height_fn) -> None:
    half = layout.half
    x, y = rng.uniform(-half * 0.8, half * 0.8, 2)
    rows, cols = rng.integers(2, 5), rng.integers(5, 14)
    yaw = rng.uniform(0, np.pi)
    radius = 0.5 * np.hypot(cols * 2.8, rows * 6)
    if not layout.free(x, y, radius):
        return
    layout.take(x, y, radius)
    u = np.array([np.cos(yaw), np.sin(yaw)])
    v = np.array([-u[1], u[0]])
    for r in range(rows):
        for c in range(cols):
            if rng.random() < 0.35:  # empty bays
                continue
            p = np.array([x, y]) + u * (c - cols / 2) * 2.8 + v * (r - rows / 2) * 6
            z = float(height_fn(p[None])[0])
            _add_car(builder, rng, p[0], p[1], yaw + np.pi / 2, z)


def _poles_along(builder, rng, road: Road, height_fn, spacing: float, height: float) -> None:
    xy = road.xy
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    side = rng.choice([-1, 1])
    builder.begin("pole")
    for dist in np.arange(rng.uniform(0, spacing), s[-1], spacing * rng.uniform(0.8, 1.2)):
        k = min(np.searchsorted(s, dist) - 1, len(seg) - 1)
        k = max(k, 0)
        d = (xy[k + 1] - xy[k]) / max(seg[k], 1e-9)
        p = xy[k] + d * (dist - s[k]) + side * (road.half_width + 1.2) * np.array([-d[1], d[0]])
        z = float(road.heights[k] if road.heights is not None else height_fn(p[None])[0])
        builder.add(*mb.cylinder(p[0], p[1], 0.15, z - 0.5, z + height, sides=4))


def _walls(builder, layout, rng, height_fn, count: int) -> None:
    half = layout.half
    for _ in range(count):
        x, y = rng.uniform(-half, half, 2)
        length = rng.uniform(10, 40)
        if not layout.free(x, y, length / 2, road_margin=1.0, margin=4):
            continue
        yaw = rng.uniform(0, np.pi)
        g = height_fn(mb.footprint_corners(x, y, length, 0.3, yaw))
        builder.begin("wall")
        builder.add(
            *mb.box(x, y, length, 0.3, yaw, float(g.min()) - 0.3, float(g.max()) + rng.uniform(1.2, 2.5))
        )
        layout.take(x, y, length / 2)


# --------------------------------------------------------------------------- road networks


def _roads_for(kind: str, rng: np.random.Generator, half: float) -> list[Road]:
    m = half * 1.1  # roads run off the scene's edge
    roads: list[Road] = []
    if kind == "lab":
        # A ring road around the park plus two crossing access roads.
        c = rng.uniform(-0.15, 0.15, 2) * half
        ring = _arc(c, half * rng.uniform(0.45, 0.6), 0, 2 * np.pi)
        ring = ring * [1, rng.uniform(0.7, 1.0)]
        roads.append(Road(ring, rng.uniform(3.5, 4.5)))
        for _ in range(2):
            a = rng.uniform(0, 2 * np.pi)
            p0 = np.array([np.cos(a), np.sin(a)]) * m
            p1 = -p0 + rng.uniform(-0.4, 0.4, 2) * half
            roads.append(Road(_smooth_polyline(rng, p0, p1, 25), rng.uniform(3, 4)))
    elif kind == "campus":
        # A skewed, irregular grid of avenues.
        ang = rng.uniform(0, np.pi / 2)
        u = np.array([np.cos(ang), np.sin(ang)])
        v = np.array([-u[1], u[0]])
        for axis, other in ((u, v), (v, u)):
            for off in np.cumsum(rng.uniform(70, 130, 3)) - half * 0.9:
                p0, p1 = other * off - axis * m * 1.4, other * off + axis * m * 1.4
                roads.append(Road(_smooth_polyline(rng, p0, p1, 6), rng.uniform(3.5, 6)))
    elif kind == "town":
        # Winding lanes between random edge points.
        for _ in range(4):
            a0, a1 = rng.uniform(0, 2 * np.pi, 2)
            p0 = np.array([np.cos(a0), np.sin(a0)]) * m
            p1 = np.array([np.cos(a1), np.sin(a1)]) * m
            if np.linalg.norm(p0 - p1) < half:
                p1 = -p0
            roads.append(Road(_smooth_polyline(rng, p0, p1, 45), rng.uniform(2.5, 3.5)))
    elif kind == "road":
        # Two highways crossing (one on an embankment and a bridge), loop ramps, a side road.
        a = rng.uniform(0, np.pi)
        c = rng.uniform(-0.2, 0.2, 2) * half
        for k in range(2):
            ang = a + k * rng.uniform(np.pi / 3, 2 * np.pi / 3)
            d = np.array([np.cos(ang), np.sin(ang)])
            roads.append(
                Road(_smooth_polyline(rng, c - d * m * 1.5, c + d * m * 1.5, 20), rng.uniform(9, 13))
            )
        for quadrant in rng.permutation(4)[: rng.integers(2, 4)]:
            r = rng.uniform(30, 50)
            ang0 = a + quadrant * np.pi / 2
            centre = c + 1.4 * r * np.array([np.cos(ang0 + np.pi / 4), np.sin(ang0 + np.pi / 4)])
            roads.append(Road(_arc(centre, r, ang0, ang0 + rng.uniform(1.2, 1.6) * np.pi), 4.0))
        p0 = rng.uniform(-1, 1, 2) * m
        roads.append(Road(_smooth_polyline(rng, p0, -p0[::-1], 40), 3.0))
    return roads


def _clip_road(road: Road, limit: float) -> Road:
    """Drop the centre-line points beyond the terrain so kerbs and cars never float past its edge."""
    keep = (np.abs(road.xy) <= limit).all(axis=1)
    return Road(road.xy[keep], road.half_width, None, road.kerb)


def _highway_profiles(rng, roads: list[Road], height_fn, builder: mb.MeshBuilder) -> None:
    """Road scene: highway 0 rises on an embankment to a bridge over highway 1; ramps interpolate."""
    hw0, hw1 = roads[0], roads[1]
    for r in roads:
        r.heights = _road_profile(r, height_fn, smooth=8)
    d, s = _polyline_distance(hw0.xy, hw1.xy)
    k = int(d.argmin())  # crossing index on highway 0
    clearance = rng.uniform(6.5, 8.0)
    idx = np.arange(len(hw0.xy))
    seg = np.linalg.norm(np.diff(hw0.xy, axis=0), axis=1).mean()
    bump = np.exp(-0.5 * ((idx - k) * seg / 90.0) ** 2)
    cross_h = float(np.interp(s[k], np.arange(len(hw1.heights)), hw1.heights))
    hw0.heights = hw0.heights + bump * max(cross_h + clearance - hw0.heights[k], 0)
    # Ramps: height blends from the embankment to the lower highway along the loop.
    for r in roads[2:-1]:
        h0 = float(np.interp(_polyline_distance(r.xy[:1], hw0.xy)[1][0], idx, hw0.heights))
        h1 = float(_road_profile(Road(r.xy[-1:], 1), height_fn, smooth=0)[0])
        r.heights = np.linspace(h0, h1, len(r.xy)) * 0.7 + r.heights * 0.3
    # The bridge deck spans highway 1's corridor where the embankment is cut away.
    span = int(np.ceil((hw1.half_width + 14) / seg))
    lo, hi = max(k - span, 0), min(k + span + 1, len(hw0.xy))
    deck = np.column_stack([hw0.xy[lo:hi], hw0.heights[lo:hi] - 0.12])
    builder.begin("bridge")
    builder.add(*mb.ribbon(deck, hw0.half_width + 0.5, 1.2))
    for j in range(lo, hi, 4):  # pillars
        builder.add(
            *mb.cylinder(
                hw0.xy[j, 0], hw0.xy[j, 1], 0.6, hw0.heights[j] - clearance - 3, hw0.heights[j] - 1.2
            )
        )
    hw0.kerb = hw1.kerb = False


SCENE_PARAMS = {
    # relief (m), buildings, size range, height range, roof weights flat/gabled/hipped, L-shape p,
    # trees, tree clusters, conifer share, parking lots, walls, car density / 100 m, pole spacing
    "lab": dict(relief=4, buildings=45, size=(12, 45), height=(5, 22), roofs=(0.7, 0.15, 0.15), lshape=0.35,
                trees=700, clusters=10, conifer=0.3, lots=6, walls=10, cars=1.5, poles=30),
    "campus": dict(relief=5, buildings=60, size=(12, 40), height=(8, 35), roofs=(0.6, 0.1, 0.3), lshape=0.4,
                   trees=800, clusters=14, conifer=0.2, lots=4, walls=8, cars=2.0, poles=25),
    "town": dict(relief=12, buildings=160, size=(7, 16), height=(3, 9), roofs=(0.1, 0.55, 0.35), lshape=0.3,
                 trees=900, clusters=18, conifer=0.4, lots=1, walls=70, cars=1.0, poles=40),
    "road": dict(relief=8, buildings=6, size=(10, 35), height=(4, 10), roofs=(0.6, 0.3, 0.1), lshape=0.2,
                 trees=350, clusters=8, conifer=0.5, lots=1, walls=4, cars=3.0, poles=35),
}  # fmt: skip


def build_scene(kind: str, seed: int = 0, extent: float = 320.0, name: str | None = None) -> Scene:
    """Build the scene `kind` (one of KINDS) deterministically from `seed` over `extent` m square."""
    if kind not in KINDS:
        raise ValueError(f"unknown scene kind {kind!r}; expected one of {', '.join(KINDS)}")
    if not 40.0 <= extent <= 2000.0:
        raise ValueError(f"scene extent {extent} m outside 40..2000 m")
    p = SCENE_PARAMS[kind]
    # The kind enters the seed so `lab` and `town` of seed 0 are unrelated.
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    half = extent / 2
    # The terrain reaches past the flyable area so edge rays still hit ground.
    pad = 60.0
    xs = np.arange(-half - pad, half + pad + 1e-9, GRID_STEP)
    gx, gy = np.meshgrid(xs, xs)
    gz = _relief(rng, gx, gy, p["relief"])
    raw = (xs, xs, gz.copy())

    def raw_height(xy):
        return _bilinear(*raw, np.atleast_2d(xy))

    builder = mb.MeshBuilder()
    roads = _clipped_roads(kind, rng, half, half + pad - GRID_STEP)
    if kind == "road":
        _highway_profiles(rng, roads, raw_height, builder)
        # Carve the lower highway last so it cuts through the embankment under the bridge.
        roads = [roads[0], *roads[2:], roads[1]]
    else:
        for r in roads:
            r.heights = _road_profile(r, raw_height)
    gz = _carve_roads(gx, gy, gz, roads)
    builder.begin("ground")
    builder.add(*mb.grid_mesh(xs, xs, gz))

    def height_fn(xy):
        return _bilinear(xs, xs, gz, np.atleast_2d(xy))

    for r in roads:
        if r.kerb:
            _add_kerbs(builder, r, height_fn)
    layout = _Layout(extent, roads)
    placed = tries = 0
    while placed < p["buildings"] and tries < p["buildings"] * 40:
        tries += 1
        placed += _add_building(
            builder, layout, rng, height_fn, p["size"], p["height"], p["roofs"], p["lshape"]
        )
    for _ in range(p["lots"]):
        _parking_lot(builder, layout, rng, height_fn)
    _walls(builder, layout, rng, height_fn, p["walls"])
    _scatter_trees(builder, layout, rng, height_fn, p["trees"], p["clusters"], p["conifer"])
    for r in roads:
        _add_cars_along(builder, rng, r, height_fn, p["cars"])
        _poles_along(builder, rng, r, height_fn, p["poles"], 8.0 if r.half_width > 6 else 6.0)
    verts, faces = builder.build()
    params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in p.items()}
    params.update(grid_step=GRID_STEP, pad=pad, buildings_placed=placed, roads=len(roads))
    return Scene(
        name or kind, kind, seed, extent, verts, faces, xs, xs, gz, params,
        builder.face_objects(), list(builder.objects),
    )  # fmt: skip
