"""Triangle-mesh primitives in numpy: terrain grid, boxes, roofs, cylinders, cones, ellipsoids.

A `MeshBuilder` collects parts and concatenates them once; faces need no consistent winding
because ray casting hits both sides.
"""

from __future__ import annotations

import numpy as np


class MeshBuilder:
    """Accumulates (vertices, faces) parts; `build()` returns float64 vertices and int32 faces.

    Parts belong to objects: `begin(tag)` starts a new object ("building", "vehicle", "tree",
    ...) and every later `add` is one of its parts, so a changed world (soar.data.changes) can
    move, remove or reshape whole objects. Tagging never changes the mesh itself.
    """

    def __init__(self) -> None:
        self._verts: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._count = 0
        self._face_object: list[int] = []  # per part: the object it belongs to
        self.objects: list[tuple[str, int]] = [("misc", -1)]  # (tag, group) per object id

    def begin(self, tag: str, group: int | None = None) -> int:
        """Start an object; `group` ties objects together (a tree's trunk and crown). Returns its id."""
        self.objects.append((tag, len(self.objects) if group is None else group))
        return len(self.objects) - 1

    def add(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self._verts.append(np.asarray(vertices, dtype=np.float64).reshape(-1, 3))
        self._faces.append(np.asarray(faces, dtype=np.int64).reshape(-1, 3) + self._count)
        self._count += len(self._verts[-1])
        self._face_object.append(len(self.objects) - 1)

    def face_objects(self) -> np.ndarray:
        """(T,) int32: the object id of every face of `build()`."""
        if not self._faces:
            return np.zeros(0, np.int32)
        return np.repeat(np.array(self._face_object, np.int32), [len(f) for f in self._faces])

    def build(self) -> tuple[np.ndarray, np.ndarray]:
        if not self._verts:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
        return np.concatenate(self._verts), np.concatenate(self._faces).astype(np.int32)


def _rot2(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def grid_mesh(xs: np.ndarray, ys: np.ndarray, heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heightfield over the grid xs x ys; heights has shape (len(ys), len(xs))."""
    gx, gy = np.meshgrid(xs, ys)
    verts = np.column_stack([gx.ravel(), gy.ravel(), heights.ravel()])
    nx = len(xs)
    i, j = np.meshgrid(np.arange(len(ys) - 1), np.arange(nx - 1), indexing="ij")
    a = (i * nx + j).ravel()
    b, c, d = a + 1, a + nx, a + nx + 1
    faces = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    return verts, faces


_BOX_FACES = np.array(
    [[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6], [0, 4, 5], [0, 5, 1],
     [1, 5, 6], [1, 6, 2], [2, 6, 7], [2, 7, 3], [3, 7, 4], [3, 4, 0]]
)  # fmt: skip


def footprint_corners(cx: float, cy: float, length: float, width: float, yaw: float) -> np.ndarray:
    """(4, 2) corners of a rotated rectangle, counter-clockwise."""
    half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [length / 2, width / 2]
    return half @ _rot2(yaw).T + [cx, cy]


def box(cx: float, cy: float, length: float, width: float, yaw: float, z0: float, z1: float):
    """A rotated box from z0 to z1."""
    c = footprint_corners(cx, cy, length, width, yaw)
    verts = np.concatenate([np.column_stack([c, np.full(4, z0)]), np.column_stack([c, np.full(4, z1)])])
    return verts, _BOX_FACES


def gable_roof(cx, cy, length, width, yaw, z_eave, rise):
    """Gabled roof: ridge along the length, two slopes and two gable triangles (the hipped roof's
    faces with a full-length ridge)."""
    return hipped_roof(cx, cy, length, width, yaw, z_eave, rise, ridge_len=length)


def hipped_roof(cx, cy, length, width, yaw, z_eave, rise, ridge_len=None):
    """Hipped roof: all four sides slope; the ridge is shortened by the width (unless ``ridge_len``)."""
    c = footprint_corners(cx, cy, length, width, yaw)
    if ridge_len is None:
        ridge_len = max(length - width, 0.0)
    ridge = footprint_corners(cx, cy, ridge_len, 0.0, yaw)[[0, 1]]
    verts = np.concatenate(
        [np.column_stack([c, np.full(4, z_eave)]), np.column_stack([ridge, np.full(2, z_eave + rise)])]
    )
    faces = np.array([[0, 1, 5], [0, 5, 4], [3, 2, 5], [3, 5, 4], [0, 3, 4], [1, 2, 5]])
    return verts, faces


def cylinder(cx: float, cy: float, radius: float, z0: float, z1: float, sides: int = 6):
    """An open-ended prism approximating a cylinder (poles, trunks, pillars)."""
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.column_stack([cx + radius * np.cos(ang), cy + radius * np.sin(ang)])
    verts = np.concatenate(
        [np.column_stack([ring, np.full(sides, z0)]), np.column_stack([ring, np.full(sides, z1)])]
    )
    k = np.arange(sides)
    n = (k + 1) % sides
    faces = np.concatenate([np.column_stack([k, n, n + sides]), np.column_stack([k, n + sides, k + sides])])
    return verts, faces


def cone(cx: float, cy: float, radius: float, z0: float, z1: float, sides: int = 8):
    """A cone with its base disc (conifer crowns)."""
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.column_stack([cx + radius * np.cos(ang), cy + radius * np.sin(ang), np.full(sides, z0)])
    verts = np.concatenate([ring, [[cx, cy, z1], [cx, cy, z0]]])
    k = np.arange(sides)
    n = (k + 1) % sides
    faces = np.concatenate(
        [np.column_stack([k, n, np.full(sides, sides)]), np.column_stack([k, n, np.full(sides, sides + 1)])]
    )
    return verts, faces


def ellipsoid(
    cx: float, cy: float, cz: float, rx: float, ry: float, rz: float, rings: int = 5, sides: int = 8
):
    """A low-poly UV ellipsoid (broadleaf crowns, shrubs)."""
    phi = np.linspace(0, np.pi, rings + 1)[1:-1]
    theta = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    p, t = np.meshgrid(phi, theta, indexing="ij")
    body = np.column_stack([
        cx + rx * (np.sin(p) * np.cos(t)).ravel(),
        cy + ry * (np.sin(p) * np.sin(t)).ravel(),
        cz + rz * np.cos(p).ravel(),
    ])  # fmt: skip
    verts = np.concatenate([body, [[cx, cy, cz + rz], [cx, cy, cz - rz]]])
    top, bottom = len(body), len(body) + 1
    faces = []
    k = np.arange(sides)
    n = (k + 1) % sides
    faces.append(np.column_stack([np.full(sides, top), k, n]))
    for r in range(rings - 2):
        a, b = r * sides + k, r * sides + n
        faces += [np.column_stack([a, b, b + sides]), np.column_stack([a, b + sides, a + sides])]
    last = (rings - 2) * sides
    faces.append(np.column_stack([last + k, last + n, np.full(sides, bottom)]))
    return verts, np.concatenate(faces)


def ribbon(centre: np.ndarray, half_width: float, thickness: float):
    """A deck of given width and thickness along a 3-D polyline (bridges, elevated ramps)."""
    centre = np.asarray(centre, dtype=np.float64)
    d = np.gradient(centre[:, :2], axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    normal = np.column_stack([-d[:, 1], d[:, 0]]) * half_width
    left = np.column_stack([centre[:, :2] + normal, centre[:, 2]])
    right = np.column_stack([centre[:, :2] - normal, centre[:, 2]])
    n = len(centre)
    verts = np.concatenate([left, right, left - [0, 0, thickness], right - [0, 0, thickness]])
    faces = []
    for a, b in ((0, 1), (2, 3), (0, 2), (1, 3)):  # top, bottom, left side, right side
        i = np.arange(n - 1)
        faces += [
            np.column_stack([a * n + i, b * n + i, b * n + i + 1]),
            np.column_stack([a * n + i, b * n + i + 1, a * n + i + 1]),
        ]
    return verts, np.concatenate(faces)
