"""UAV flights over a scene (and ground runs: `drive`): routes, speeds, altitudes, headings, attitude.

Each sequence has its own route family (lawn-mower sweeps at different angles and lane
offsets, loops, random waypoint tours), a smooth varying speed, an altitude profile with
climbs, descents and slow drift within 40-85 m, and a heading that is only sometimes tied to
the direction of travel: crab flight, backwards flight, spins and fixed world headings turn
it through the full circle. Roll and pitch follow from the acceleration as for a multirotor
(the thrust vector tilts towards the acceleration), plus a little turbulence.
"""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

G = 9.81
DT = 0.1  # internal simulation step (s); frames are sampled from it
MAX_TILT_DEG = 8.0


@dataclass(frozen=True)
class FlightPlan:
    """What makes one sequence differ from another."""

    route: str  # "lawnmower" | "loop" | "tour"
    angle_deg: float  # main direction of the route
    lane_spacing: float
    lane_offset: float
    alt_start: float
    alt_end: float
    speed_mean: float


def default_plans(rng: np.random.Generator, extent: float = 320.0) -> dict[str, FlightPlan]:
    """Four sequences: 01/02 train, 03/04 test; tests cross the training routes at other angles/altitudes.

    Over a scene larger than the 320 m reference the drones fly faster (``coverage``)."""
    u = rng.uniform
    a = u(0, 180)
    v = coverage(extent).speed_scale
    return {
        "01": FlightPlan("lawnmower", a, u(55, 70), 0.0, u(45, 55), u(60, 70), 5.5 * v),
        "02": FlightPlan("loop", a + 90, 0.0, 0.0, u(65, 75), u(75, 85), 6.0 * v),
        "03": FlightPlan("lawnmower", a + u(30, 60), u(60, 80), u(15, 30), u(75, 85), u(45, 55), 5.0 * v),
        "04": FlightPlan("tour", a + u(100, 150), 0.0, 0.0, u(40, 50), u(70, 80), 6.5 * v),
    }


# The benchmark's scenes: 320 m flown by 200 frames at 1 Hz. Its lawn-mower route (lanes ~62 m
# apart over the scene less a 30 m margin) is ~1.34 km, of which 200 s at 5.5 m/s fly ~0.8.
REFERENCE_EXTENT = 320.0
REFERENCE_FRAMES = 200
MEAN_LANE_SPACING = 62.5
MAX_SPEED_SCALE = 2.0  # 11-13 m/s: a survey multirotor's cruise


@dataclass(frozen=True)
class Coverage:
    """How flights over a scene of some extent cover it as the reference scene's do."""

    extent: float
    route_scale: float  # lawn-mower route length against the reference scene's
    speed_scale: float  # drones fly this much faster ...
    frames: int  # ... and this many frames per sequence at 1 Hz


def _lawnmower_length(extent: float) -> float:
    span = 2 * (extent / 2 - min(30.0, 0.3 * extent / 2))
    return (span / MEAN_LANE_SPACING + 1) * span


def coverage(extent: float) -> Coverage:
    """Frames (at 1 Hz) and speed for flights that cover a scene of ``extent`` metres as 200 frames
    cover 320 m: the lawn-mower route grows with the area (lanes stay a sensor swath apart), so the
    flown distance must too; speed takes up to 2x of it, frames the rest. The reference scene
    gets the reference plan unchanged (so its data stays byte-identical)."""
    if not extent > 0:
        raise ValueError(f"extent must be > 0, got {extent}")
    ratio = _lawnmower_length(extent) / _lawnmower_length(REFERENCE_EXTENT)
    if ratio <= 1.0:
        return Coverage(extent, ratio, 1.0, REFERENCE_FRAMES)
    speed = min(MAX_SPEED_SCALE, float(np.sqrt(ratio)))
    frames = int(np.ceil(REFERENCE_FRAMES * ratio / speed))
    return Coverage(extent, ratio, speed, frames)


def _rot2(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _waypoints(plan: FlightPlan, rng: np.random.Generator, half: float) -> np.ndarray:
    lim = half
    if plan.route == "lawnmower":
        spacing = min(plan.lane_spacing, lim)  # small scenes still get several lanes
        lanes = np.arange(-lim + plan.lane_offset % spacing, lim + 1e-9, spacing)
        if len(lanes) < 2:
            lanes = np.array([-lim, lim])
        pts = []
        for i, y in enumerate(lanes):
            xs = (-lim, lim) if i % 2 == 0 else (lim, -lim)
            jitter = rng.normal(0, 6, 2)
            pts += [
                (xs[0], y + jitter[0]),
                (0.0 + rng.normal(0, 20), y + rng.normal(0, 8)),
                (xs[1], y + jitter[1]),
            ]
        wp = np.array(pts) @ _rot2(plan.angle_deg).T
    elif plan.route == "loop":
        # Two laps of a wobbly ellipse with different radii, then a diagonal cross.
        ang = np.linspace(0, 4 * np.pi, 17)[:-1] + np.radians(plan.angle_deg)
        radius = (
            lim
            * (0.85 - 0.3 * (ang > 2 * np.pi + np.radians(plan.angle_deg)))
            * rng.uniform(0.85, 1.1, ang.size)
        )
        wp = np.column_stack([np.cos(ang) * radius, np.sin(ang) * radius * rng.uniform(0.6, 0.9)])
        wp = np.concatenate(
            [wp, [[-lim * 0.7, lim * 0.6], [lim * 0.7, -lim * 0.6]] @ _rot2(plan.angle_deg).T]
        )
    elif plan.route == "tour":
        pts = [rng.uniform(-lim, lim, 2)]
        leg = 90.0 if lim >= 45.0 else 1.2 * lim  # tiny scenes (survey tiles) cannot fit 90 m legs
        while len(pts) < 14:  # random waypoints at least 90 m apart: long irregular legs
            p = rng.uniform(-lim, lim, 2)
            if np.linalg.norm(p - pts[-1]) > leg:
                pts.append(p)
        wp = np.array(pts)
    else:
        raise ValueError(f"unknown route {plan.route!r}")
    return np.clip(wp, -lim, lim)


def _catmull_rom(wp: np.ndarray, samples_per_leg: int = 60) -> np.ndarray:
    p = np.concatenate([wp[:1], wp, wp[-1:]])
    t = np.linspace(0, 1, samples_per_leg, endpoint=False)[:, None]
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(
            0.5
            * (
                (2 * p1)
                + (-p0 + p2) * t
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3
            )
        )
    out.append(p[-2:-1])
    return np.concatenate(out)


def _smooth_noise(rng: np.random.Generator, n: int, scale_steps: float) -> np.ndarray:
    """Zero-mean smooth noise of unit std with correlation length `scale_steps`."""
    x = rng.normal(size=n + int(6 * scale_steps))
    k = np.exp(-0.5 * (np.arange(-3 * scale_steps, 3 * scale_steps + 1) / scale_steps) ** 2)
    y = np.convolve(x, k / k.sum(), mode="same")[:n]
    return (y - y.mean()) / (y.std() + 1e-12)


def _lowpass(x: np.ndarray, seconds: float) -> np.ndarray:
    w = max(int(seconds / DT), 1)
    k = np.ones(2 * w + 1) / (2 * w + 1)
    return np.convolve(np.pad(x, w, mode="edge"), k, mode="valid")


def _yaw_offsets(rng: np.random.Generator, heading: np.ndarray) -> np.ndarray:
    """Unwrapped yaw (rad) from a random sequence of heading modes."""
    n = len(heading)
    yaw = np.empty(n)
    i = 0
    current = heading[0]
    while i < n:
        mode = rng.choice(["follow", "crab", "backwards", "spin", "fixed"], p=[0.3, 0.2, 0.1, 0.2, 0.2])
        length = int(rng.uniform(8, 30) / DT)
        seg = slice(i, min(i + length, n))
        m = seg.stop - seg.start
        if mode == "follow":
            target = heading[seg] + rng.normal(0, 0.15)
        elif mode == "crab":
            target = heading[seg] + rng.choice([-1, 1]) * np.pi / 2 + rng.normal(0, 0.2)
        elif mode == "backwards":
            target = heading[seg] + np.pi
        elif mode == "spin":  # a full turn (or more) at 20-45 deg/s
            rate = rng.choice([-1, 1]) * np.radians(rng.uniform(20, 45))
            target = current + rate * DT * np.arange(1, m + 1)
        else:  # a fixed world heading, whatever the path does
            target = np.full(m, current + rng.uniform(-np.pi, np.pi))
        # Choose the 2*pi branch nearest the current yaw so a mode switch is no full spin.
        target = target + 2 * np.pi * np.round((current - target[0]) / (2 * np.pi))
        yaw[seg] = target
        current = target[-1]
        i = seg.stop
    return _lowpass(yaw, 1.5)


def _attitude(acc: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R_world_body (n, 3, 3): body z along the thrust (acc + g up), body x towards the yaw heading."""
    a = acc.copy()
    horiz = np.linalg.norm(a[:, :2], axis=1)
    cap = G * np.tan(np.radians(MAX_TILT_DEG))
    a[:, :2] *= np.minimum(1.0, cap / np.maximum(horiz, 1e-9))[:, None]
    z = a + np.array([0.0, 0.0, G])
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    h = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
    x = h - (h * z).sum(1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def _small_rotations(rng: np.random.Generator, n: int, std_deg: float) -> np.ndarray:
    """Smooth small roll/pitch perturbations (turbulence) as rotation matrices."""
    r = np.radians(std_deg) * _smooth_noise(rng, n, 15)
    p = np.radians(std_deg) * _smooth_noise(rng, n, 15)
    cr, sr, cp, sp = np.cos(r), np.sin(r), np.cos(p), np.sin(p)
    out = np.zeros((n, 3, 3))
    # R_y(p) @ R_x(r)
    out[:, 0] = np.stack([cp, sp * sr, sp * cr], -1)
    out[:, 1] = np.stack([np.zeros(n), cr, -sr], -1)
    out[:, 2] = np.stack([-sp, cp * sr, cp * cr], -1)
    return out


def fly(
    plan: FlightPlan,
    rng: np.random.Generator,
    half_extent: float,
    ground_ref: float,
    frames: int,
    rate_hz: float,
    margin: float = 30.0,
    alt_range: tuple[float, float] = (40.0, 85.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Body->world poses (frames, 4, 4) float64 and timestamps (frames,) of one flight."""
    if frames < 1 or rate_hz <= 0:
        raise ValueError("frames must be >= 1 and rate_hz > 0")
    margin = min(margin, 0.3 * half_extent)
    duration = frames / rate_hz
    n = int(np.ceil(duration / DT)) + 1
    path = _catmull_rom(_waypoints(plan, rng, half_extent - margin))
    # Speed varies smoothly between about 0.4x and 1.6x its mean, never below 1 m/s (hover-ish).
    speed = np.maximum(plan.speed_mean * (1 + 0.35 * _smooth_noise(rng, n, 80)), 1.0)
    xy = _along(path, speed, rng)
    xy = np.column_stack([_lowpass(xy[:, 0], 1.0), _lowpass(xy[:, 1], 1.0)])
    # Altitude above the scene datum: a ramp start -> end, a mid-flight step and slow drift.
    t = np.arange(n) * DT
    ramp = plan.alt_start + (plan.alt_end - plan.alt_start) * np.clip(t / duration, 0, 1)
    step = rng.uniform(-8, 8) * (1 / (1 + np.exp(-(t - rng.uniform(0.3, 0.7) * duration) / 6)))
    alt = np.clip(ramp + step + 3.0 * _smooth_noise(rng, n, 200), *alt_range)
    alt = _lowpass(alt, 2.0)
    pos = np.column_stack([xy, ground_ref + alt])
    vel = np.gradient(pos, DT, axis=0)
    acc = np.gradient(_lowpass_cols(vel, 1.0), DT, axis=0)
    heading = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    yaw = _yaw_offsets(rng, heading)
    rot = _attitude(acc, yaw) @ _small_rotations(rng, n, 0.7)
    return _sample(pos, rot, frames, rate_hz)


def _along(path: np.ndarray, speed: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Positions every DT at `speed` along `path` from a start in its first tenth; back at its end."""
    s_path = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = np.concatenate([[0], np.cumsum(speed[:-1] * DT)]) + rng.uniform(0, 0.1) * s_path[-1]
    s = np.abs((s + s_path[-1]) % (2 * s_path[-1]) - s_path[-1])
    return np.column_stack([np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])])


def _sample(pos: np.ndarray, rot: np.ndarray, frames: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Body->world poses (frames, 4, 4) and stamps at `rate_hz` from the DT steps' positions and attitudes."""
    idx = np.minimum(np.round(np.arange(frames) / rate_hz / DT).astype(int), len(pos) - 1)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, :3] = rot[idx]
    poses[:, :3, 3] = pos[idx]
    return poses, np.arange(frames) / rate_hz


def _lowpass_cols(x: np.ndarray, seconds: float) -> np.ndarray:
    return np.column_stack([_lowpass(x[:, k], seconds) for k in range(x.shape[1])])


# A ground platform: speed band (m/s), gait bob (m), sway (deg), clearance from obstacles (m), sensor heights.
Platform = namedtuple("Platform", "speed bob sway_deg clearance height")
PLATFORMS = {  # speeds a margin inside 5-10 and 1-1.5 m/s: a frame's chord across a bend is shorter
    "ground-car": Platform((5.5, 9.5), 0.0, 0.0, 2.5, (1.8, 1.8)),
    "ground-walk": Platform((1.05, 1.45), 0.03, 2.5, 1.0, (1.45, 1.65)),
}


def street_route(
    xs: np.ndarray, clear: np.ndarray, min_clear: float, length: float, rng: np.random.Generator
) -> np.ndarray:
    """Waypoints (K, 2) >= `length` m over grid cells (axes xs, xs) `min_clear` from obstacles: shortest
    paths in the largest open area that keep to the middle of streets, each leg to a cell ahead."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, dijkstra

    n, step, c, ok = len(xs), xs[1] - xs[0], clear.ravel(), clear >= min_clear
    ok[[0, -1]] = ok[:, [0, -1]] = False  # so that np.roll links no cells across the border
    rows, cols, costs = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        rows.append(np.flatnonzero(ok & np.roll(ok, (-di, -dj), (0, 1))))
        cols.append(rows[-1] + di * n + dj)
        costs.append(step * np.hypot(di, dj) * (1 + 8 / np.minimum(c[rows[-1]], c[cols[-1]])))
    graph = coo_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))), (n * n,) * 2)
    label = connected_components(graph, directed=False)[1]
    big = np.flatnonzero(ok.ravel() & (label == np.bincount(label[ok.ravel()]).argmax()))
    cell_xy = np.column_stack([xs[np.arange(n * n) % n], xs[np.arange(n * n) // n]])
    node, route, heading = rng.choice(big), [], rng.normal(size=2)
    while len(route) < length / step:
        dist, pred = dijkstra(graph, directed=False, indices=node, return_predecessors=True)
        d = dist[big] / dist[big].max()
        cand = rng.choice(big[(d > 0.2) & (d < 0.6)], 16)
        leg = [cand[np.argmax((cell_xy[cand] - cell_xy[node]) @ heading / (dist[cand] + 1e-9))]]
        while leg[-1] != node:
            leg.append(pred[leg[-1]])
        route += leg[:0:-1]  # from the node to the cell before the target (the next node)
        node, heading = leg[0], cell_xy[leg[0]] - cell_xy[leg[min(8, len(leg) - 1)]]
    wp = cell_xy[np.array([*route, node])[:: max(1, round(4 / step))]]  # a waypoint every ~4 m
    for _ in range(10):  # no hairpins (a dead end's U-turn): drop the tips of turns sharper than 120 deg
        d = np.diff(wp, axis=0) / (np.linalg.norm(np.diff(wp, axis=0), axis=1, keepdims=True) + 1e-9)
        wp = np.delete(wp, 1 + np.flatnonzero((d[1:] * d[:-1]).sum(1) < -0.5), axis=0)
    return wp


def drive(
    plan: FlightPlan,
    platform: Platform,
    rng: np.random.Generator,
    route: np.ndarray,
    height_fn: Callable[[np.ndarray], np.ndarray],
    frames: int,
    rate_hz: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Body->world poses and stamps of a ground run along `route`, `plan.alt_start` above the
    terrain (height_fn), level with its yaw along the path, plus the walker's gait bob and sway."""
    n = int(np.ceil(frames / rate_hz / DT)) + 1
    speed = np.clip(plan.speed_mean * (1 + 0.15 * _smooth_noise(rng, n, 50)), *platform.speed)
    xy = _along(_catmull_rom(route, 20), speed, rng)
    t, f = np.arange(n) * DT, rng.uniform(1.7, 2.0)  # f: steps per second
    pos = np.column_stack([xy, height_fn(xy) + plan.alt_start + platform.bob * np.sin(2 * np.pi * f * t)])
    vel = np.gradient(pos, DT, axis=0)
    yaw = _lowpass(np.unwrap(np.arctan2(vel[:, 1], vel[:, 0])), 0.5)
    sway = np.tan(np.radians(platform.sway_deg) * np.sin(np.pi * f * t + rng.uniform(0, 2 * np.pi)))
    rot = _attitude(G * sway[:, None] * np.column_stack([-np.sin(yaw), np.cos(yaw), 0 * yaw]), yaw)  # roll
    return _sample(pos, rot, frames, rate_hz)
