"""A world that changes between the mapping flights and the test flights.

`change_world(scene, level, seed)` returns the scene's mesh as a later flight sees it:
vehicles moved, added and removed; trees grown, felled, planted and leaf-off (a porous
crown of small branch facets that part of the beams pass through, with partial returns
inside the canopy); buildings added and demolished; shipping containers (some stacked);
scaffolding along facades; seasonal ground (snow over the terrain, or long grass that
roughens it). Levels ``none`` / ``mild`` / ``strong`` state their amounts in ``LEVELS``
(per 10 hectares, scaled to the scene's area); every change is drawn from ``seed`` and
counted in the returned report, so a test can check that the world changed as stated.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from soar.data import meshbuild as mb
from soar.data.scenes import Scene

HECTARES_REF = 10.0  # the amounts of a level are per this many hectares


@dataclass(frozen=True)
class ChangeAmounts:
    """What changes between mapping and test flights (fractions of what exists; counts per 10 ha)."""

    vehicles_moved: float = 0.0
    vehicles_removed: float = 0.0
    vehicles_added: float = 0.0
    containers_added: float = 0.0
    scaffolds_added: float = 0.0  # facades of existing buildings wrapped in scaffolding
    trees_felled: float = 0.0
    trees_grown: float = 0.0  # grown by 10-30 % in height and crown
    trees_added: float = 0.0
    leaf_off: float = 0.0  # broadleaf crowns that lose their leaves (porous)
    buildings_added: float = 0.0
    buildings_demolished: float = 0.0
    ground: str = "none"  # "none" | "snow" (0.2-0.4 m over the terrain) | "long_grass" (0-0.6 m)


LEVELS: dict[str, ChangeAmounts] = {
    "none": ChangeAmounts(),
    "mild": ChangeAmounts(
        vehicles_moved=0.2, vehicles_removed=0.1, vehicles_added=60, containers_added=20,
        scaffolds_added=1, trees_felled=0.05, trees_grown=0.1, trees_added=40, leaf_off=0.2,
        buildings_added=2, buildings_demolished=1, ground="long_grass",
    ),
    "strong": ChangeAmounts(
        vehicles_moved=0.5, vehicles_removed=0.3, vehicles_added=250, containers_added=150,
        scaffolds_added=4, trees_felled=0.2, trees_grown=0.3, trees_added=200, leaf_off=0.6,
        buildings_added=8, buildings_demolished=6, ground="snow",
    ),
}  # fmt: skip


@dataclass
class ChangedWorld:
    """The mesh of the changed world, its objects and what was changed (counts by kind)."""

    vertices: np.ndarray
    faces: np.ndarray
    face_object: np.ndarray
    objects: list[tuple[str, int]]
    report: dict[str, Any]


class _World:
    """Editable objects of a scene: per object its (vertices, faces) in object-local indexing."""

    def __init__(self, scene: Scene) -> None:
        if len(scene.face_object) != len(scene.faces):
            raise ValueError("the scene has no object table (a survey mesh cannot be changed by objects)")
        self.tags = [t for t, _ in scene.objects]
        self.groups = [g for _, g in scene.objects]
        order = np.argsort(scene.face_object, kind="stable")
        bounds = np.searchsorted(scene.face_object[order], np.arange(len(scene.objects) + 1))
        self.parts: list[tuple[np.ndarray, np.ndarray] | None] = []
        for k in range(len(scene.objects)):
            f = scene.faces[order[bounds[k] : bounds[k + 1]]]
            used, local = np.unique(f, return_inverse=True)
            self.parts.append((scene.vertices[used].copy(), local.reshape(-1, 3)) if len(f) else None)

    def ids(self, *tags: str) -> list[int]:
        return [k for k, t in enumerate(self.tags) if t in tags and self.parts[k] is not None]

    def add(self, tag: str, verts: np.ndarray, faces: np.ndarray, group: int | None = None) -> int:
        self.tags.append(tag)
        self.groups.append(len(self.groups) if group is None else group)
        self.parts.append((np.asarray(verts, np.float64), np.asarray(faces, np.int64)))
        return len(self.parts) - 1

    def remove(self, k: int) -> None:
        self.parts[k] = None

    def footprint(self, k: int) -> tuple[np.ndarray, float]:
        part = self.parts[k]
        assert part is not None
        xy = part[0][:, :2]
        centre = (xy.min(0) + xy.max(0)) / 2
        return centre, float(np.linalg.norm(xy - centre, axis=1).max())

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[str, int]]]:
        verts, faces, owner, count = [], [], [], 0
        for k, part in enumerate(self.parts):
            if part is None:
                continue
            verts.append(part[0])
            faces.append(part[1] + count)
            owner.append(np.full(len(part[1]), k, np.int32))
            count += len(part[0])
        return (
            np.concatenate(verts),
            np.concatenate(faces).astype(np.int32),
            np.concatenate(owner),
            list(zip(self.tags, self.groups, strict=True)),
        )


class _Free:
    """Where new objects may go: off existing objects and on the flyable area."""

    def __init__(self, world: _World, half: float) -> None:
        keep = [k for k in range(len(world.parts)) if world.parts[k] is not None]
        keep = [k for k in keep if world.tags[k] not in ("ground", "kerb", "pole", "misc")]
        discs = [world.footprint(k) for k in keep]
        self.discs = [(c[0], c[1], r) for c, r in discs]
        self.half = half

    def place(self, rng: np.random.Generator, radius: float, tries: int = 60) -> np.ndarray | None:
        arr = np.array(self.discs) if self.discs else np.zeros((0, 3))
        for _ in range(tries):
            p = rng.uniform(-self.half + radius, self.half - radius, 2)
            if len(arr) and (np.hypot(arr[:, 0] - p[0], arr[:, 1] - p[1]) < arr[:, 2] + radius).any():
                continue
            self.discs.append((p[0], p[1], radius))
            return p
        return None


def _count(amount: float, scale: float, rng: np.random.Generator) -> int:
    """A per-10-ha count scaled to the scene, rounded at random so small scenes still get some."""
    x = amount * scale
    return int(np.floor(x) + (rng.random() < x - np.floor(x)))


def _pick(rng: np.random.Generator, ids: list[int], fraction: float) -> list[int]:
    n = round(fraction * len(ids))
    return [ids[i] for i in rng.permutation(len(ids))[:n]] if n else []


def _box_part(cx, cy, length, width, yaw, z0, z1) -> tuple[np.ndarray, np.ndarray]:
    return mb.box(cx, cy, length, width, yaw, z0, z1)


def _merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    b = mb.MeshBuilder()
    for v, f in parts:
        b.add(v, f)
    return b.build()


def _porous_crown(rng: np.random.Generator, verts: np.ndarray, porosity: float = 0.5):
    """Small branch facets scattered through a crown's volume: about `porosity` of the beams
    crossing the crown pass it, the others return from somewhere inside."""
    lo, hi = verts.min(0), verts.max(0)
    centre, radii = (lo + hi) / 2, np.maximum((hi - lo) / 2, 0.3)
    area = np.pi * radii[0] * radii[1]
    facet = 0.12  # m^2 of one facet (about 0.5 m triangles)
    n = max(int(np.ceil(-np.log(porosity) * area / facet)), 8)
    u = rng.normal(size=(n, 3))
    u *= (rng.random(n) ** (1 / 3) / np.linalg.norm(u, axis=1))[:, None]
    p = centre + u * radii
    tri = p[:, None, :] + rng.normal(0, 0.3, (n, 3, 3))
    return tri.reshape(-1, 3), np.arange(3 * n).reshape(-1, 3)


def _scaffold(rng: np.random.Generator, building: np.ndarray, ground: float):
    """Poles and decks along the longer side of a building's footprint, up to its eaves."""
    xy = building[:, :2]
    c = xy.mean(0)
    _, _, vt = np.linalg.svd(xy - c, full_matrices=False)
    u, v = vt[0], vt[1]
    su, sv = (xy - c) @ u, (xy - c) @ v
    length = float(su.max() - su.min())
    top = float(building[:, 2].max()) - 1.0
    side = rng.choice([-1.0, 1.0])
    off = (sv.max() if side > 0 else -sv.min()) + 1.2
    base = c + u * (su.max() + su.min()) / 2 + side * v * off
    yaw = float(np.arctan2(u[1], u[0]))
    parts = []
    for s in np.arange(-length / 2, length / 2 + 1e-6, 2.5):
        p = base + u * s
        for d in (0.0, 0.8):
            q = p + side * v * d
            parts.append(mb.cylinder(q[0], q[1], 0.05, ground, top, sides=4))
    for z in np.arange(ground + 2.0, top, 2.0):
        parts.append(
            mb.box(base[0] + side * v[0] * 0.4, base[1] + side * v[1] * 0.4, length, 0.8, yaw, z, z + 0.06)
        )
    return _merge(parts)


@dataclass
class _Edit:
    """A change of a scene under way: the editable world, where new objects may go, the one
    generator every change draws from, the amounts and the scene's area in units of 10 ha."""

    scene: Scene
    world: _World
    free: _Free
    rng: np.random.Generator
    amounts: ChangeAmounts
    scale: float

    def ground_at(self, p: np.ndarray) -> float:
        return float(self.scene.ground_height(np.atleast_2d(p))[0])

    def count(self, amount: float) -> int:
        """``_count`` of a per-10-ha amount for this scene (one draw)."""
        return _count(amount, self.scale, self.rng)


def change_world(scene: Scene, level: str | ChangeAmounts, seed: int) -> ChangedWorld:
    """The scene as a later flight sees it, changed by `level` (a name of LEVELS or amounts)."""
    if isinstance(level, str) and level not in LEVELS:
        raise ValueError(f"unknown change level {level!r}; expected one of {', '.join(LEVELS)}")
    amounts = LEVELS[level] if isinstance(level, str) else level
    rng = np.random.default_rng([seed, 0xC4A9])
    world = _World(scene)
    scale = scene.extent**2 / 1e4 / HECTARES_REF
    edit = _Edit(scene, world, _Free(world, scene.extent / 2 - 5.0), rng, amounts, scale)
    # One generator for every change, in this order: reordering the steps would change every
    # world drawn from a seed (the benchmark's test flights are recorded from these seeds).
    vehicles = _change_vehicles(edit)
    containers = sum(_add_container(edit) for _ in range(edit.count(amounts.containers_added)))
    trees = _change_trees(edit)
    buildings = _change_buildings(edit)
    _change_ground(edit)
    report: dict[str, Any] = {
        "level": level if isinstance(level, str) else "custom",
        "amounts": asdict(amounts),
        **vehicles,
        "containers_added": containers,
        **trees,
        **buildings,
        "ground": amounts.ground,
    }
    verts, faces, owner, objects = world.mesh()
    return ChangedWorld(verts, faces, owner, objects, report)


def _change_vehicles(e: _Edit) -> dict[str, int]:
    """Remove some vehicles, move some of the rest (a few metres along their axis or to a new
    place, following the ground), add new ones; the counts for the report."""
    world, rng = e.world, e.rng
    vehicles = world.ids("vehicle")
    removed = _pick(rng, vehicles, e.amounts.vehicles_removed)
    for k in removed:
        world.remove(k)
    rest = [k for k in vehicles if k not in set(removed)]
    moved = _pick(rng, rest, e.amounts.vehicles_moved)
    for k in moved:
        v, f = world.parts[k]  # type: ignore[misc]
        shift = rng.normal(0, 6.0, 2)
        c = v[:, :2].mean(0) + shift
        v = v + np.array([shift[0], shift[1], e.ground_at(c) - e.ground_at(c - shift)])
        world.parts[k] = (v, f)
    added = sum(_add_vehicle(e) for _ in range(e.count(e.amounts.vehicles_added)))
    return {"vehicles_removed": len(removed), "vehicles_moved": len(moved), "vehicles_added": added}


def _add_vehicle(e: _Edit) -> bool:
    """A car (85 %: body and cabin) or a van/truck on a free spot; False where none was found."""
    rng = e.rng
    p = e.free.place(rng, 3.0)
    if p is None:
        return False
    length = rng.uniform(4.0, 5.2) if rng.random() < 0.85 else rng.uniform(7, 12)
    width, body = (1.8, 0.8) if length < 6 else (2.5, 2.5)
    z, yaw = e.ground_at(p) - 0.1, rng.uniform(0, np.pi)
    parts = [_box_part(p[0], p[1], length, width, yaw, z + 0.3, z + 0.3 + body)]
    if length < 6:
        parts.append(_box_part(p[0], p[1], length * 0.5, width * 0.9, yaw, z + 1.1, z + 1.5))
    e.world.add("vehicle", *_merge(parts))
    return True


def _add_container(e: _Edit) -> bool:
    """A 20 or 40 ft shipping container, stacked two high 30 % of the time; False where no spot."""
    rng = e.rng
    length = 6.06 if rng.random() < 0.6 else 12.19
    p = e.free.place(rng, length / 2 + 1.0)
    if p is None:
        return False
    z, yaw = e.ground_at(p), rng.uniform(0, np.pi)
    stack = 1 + int(rng.random() < 0.3)
    e.world.add("container", *_box_part(p[0], p[1], length, 2.44, yaw, z - 0.1, z + 2.59 * stack))
    return True


def _change_trees(e: _Edit) -> dict[str, int]:
    """Fell, grow, leaf-off, plant; the counts for the report."""
    world = e.world
    trunks = world.ids("trunk")
    crowns: dict[int, int] = {world.groups[k]: k for k in world.ids("crown", "conifer")}
    felled = _pick(e.rng, trunks, e.amounts.trees_felled)
    for k in felled:
        world.remove(k)
        if k in crowns:
            world.remove(crowns[k])
    standing = [k for k in trunks if k not in set(felled)]
    grown = _pick(e.rng, standing, e.amounts.trees_grown)
    for k in grown:
        _grow_tree(e, k, crowns.get(k))
    broadleaf = [k for k in standing if k in crowns and world.tags[crowns[k]] == "crown"]
    leafless = _pick(e.rng, broadleaf, e.amounts.leaf_off)
    for k in leafless:
        j = crowns[k]
        v, _ = world.parts[j]  # type: ignore[misc]
        world.remove(j)
        world.add("porous_crown", *_porous_crown(e.rng, v), group=k)
    planted = sum(_plant_tree(e) for _ in range(e.count(e.amounts.trees_added)))
    return {
        "trees_felled": len(felled),
        "trees_grown": len(grown),
        "trees_leaf_off": len(leafless),
        "trees_added": planted,
    }


def _grow_tree(e: _Edit, trunk: int, crown: int | None) -> None:
    """A tree (trunk and crown) scaled by 10-30 % about the foot of its trunk."""
    s = e.rng.uniform(1.1, 1.3)
    v, _ = e.world.parts[trunk]  # type: ignore[misc]
    base = np.array([v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min()])
    for j in (trunk, crown):
        if j is not None and e.world.parts[j] is not None:
            vj, fj = e.world.parts[j]  # type: ignore[misc]
            e.world.parts[j] = (base + (vj - base) * s, fj)


def _plant_tree(e: _Edit) -> bool:
    """A new broadleaf tree (trunk and crown) on a free spot; False where none was found."""
    rng = e.rng
    r = rng.uniform(1.8, 4.5)
    p = e.free.place(rng, r * 0.7)
    if p is None:
        return False
    g, h = e.ground_at(p), rng.uniform(5, 16)
    t = e.world.add("trunk", *mb.cylinder(p[0], p[1], 0.25, g - 0.3, g + h * 0.45, sides=5))
    rz = h * 0.35
    e.world.add("crown", *mb.ellipsoid(p[0], p[1], g + h - rz, r, r * rng.uniform(0.8, 1.2), rz), group=t)
    return True


def _change_buildings(e: _Edit) -> dict[str, int]:
    """Wrap some buildings in scaffolding, demolish some, build new ones; the counts for the report."""
    world, rng = e.world, e.rng
    buildings = world.ids("building")
    n_scaffold = min(e.count(e.amounts.scaffolds_added), len(buildings))
    wrapped = [buildings[i] for i in rng.permutation(len(buildings))[:n_scaffold]]
    for k in wrapped:
        v, _ = world.parts[k]  # type: ignore[misc]
        world.add("scaffold", *_scaffold(rng, v, e.ground_at(v[:, :2].mean(0))))
    n_demolish = min(e.count(e.amounts.buildings_demolished), len(buildings))
    demolished = [buildings[i] for i in rng.permutation(len(buildings))[:n_demolish]]
    for k in demolished:
        world.remove(k)
    built = sum(_add_building(e) for _ in range(e.count(e.amounts.buildings_added)))
    return {
        "scaffolds_added": len(wrapped),
        "buildings_demolished": len(demolished),
        "buildings_added": built,
    }


def _add_building(e: _Edit) -> bool:
    """A box building 12-35 m a side, 6-20 m above the highest ground under it; False where no spot."""
    rng = e.rng
    length, width = sorted(rng.uniform(12, 35, 2))[::-1]
    p = e.free.place(rng, 0.5 * float(np.hypot(length, width)) + 2.0)
    if p is None:
        return False
    yaw = rng.uniform(0, np.pi)
    corners = mb.footprint_corners(p[0], p[1], length, width, yaw)
    g = e.scene.ground_height(corners)
    top = float(g.max()) + rng.uniform(6, 20)
    e.world.add("building", *_box_part(p[0], p[1], length, width, yaw, float(g.min()) - 0.5, top))
    return True


def _change_ground(e: _Edit) -> None:
    """Seasonal ground: the terrain grid's vertices raised (snow) or roughened (long grass)."""
    if e.amounts.ground == "none":
        return
    for k in e.world.ids("ground"):
        v, f = e.world.parts[k]  # type: ignore[misc]
        if e.amounts.ground == "snow":
            v = v + np.array([0.0, 0.0, e.rng.uniform(0.2, 0.4)])
        elif e.amounts.ground == "long_grass":
            v = v.copy()
            v[:, 2] += e.rng.uniform(0.0, 0.6, len(v))
        else:
            raise ValueError(f"unknown ground change {e.amounts.ground!r}")
        e.world.parts[k] = (v, f)
