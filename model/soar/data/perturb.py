"""Perturbed copies of held-out frames, for calibrating the confidence at map build.

A map's own held-out frames nearly all localize, so a confidence fitted on them alone says
"yes" to everything; the test flights of the realism benchmark do not. These perturbations
need no scene mesh (they work on any recording's frames) and are drawn from their own seed,
so a map is never calibrated on the benchmark's test perturbations:

- ``imu``: the gravity prior tilted by 0.5-5 degrees while its sigma still says 0.3;
- ``changes``: objects removed (every point above the local ground inside 2-16 discs of
  3-15 m) and clutter added (1-20 box surfaces of 2-12 m, 1.5-8 m high, sampled at 0.5 m),
  the ground raised or roughened by up to 0.4 m (snow, long grass);
- ``motion``: the scan bent as an undeskewed sweep is (up to 15 m/s and 60 deg/s over a
  100 ms revolution about the sensor's spin axis), sent without its per-point time;
- ``sparse``: 40-80 % of the points dropped (another, sparser sensor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from soar.geometry.deskew import SweepMotion, sweep_poses

KINDS = ("imu", "changes", "motion", "sparse")


@dataclass
class PerturbedFrame:
    points: np.ndarray
    pose: np.ndarray
    gravity: np.ndarray | None
    gravity_sigma_deg: float
    index: int
    timestamp: float = 0.0
    perturbation: str = ""


def _tilt(down: np.ndarray, deg: float, rng: np.random.Generator) -> np.ndarray:
    d = down / np.linalg.norm(down)
    ref = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, ref)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    phi = rng.uniform(0, 2 * np.pi)
    axis = math.cos(phi) * e1 + math.sin(phi) * e2
    a = math.radians(deg)
    return d * math.cos(a) + np.cross(axis, d) * math.sin(a)


def _changes(points: np.ndarray, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Remove objects and add clutter, in the world's vertical (from the frame's pose)."""
    world = points @ pose[:3, :3].T + pose[:3, 3]
    keep = np.ones(len(points), bool)
    for _ in range(rng.integers(2, 17)):
        c = world[rng.integers(len(world)), :2]
        r = rng.uniform(3, 15)
        inside = np.hypot(world[:, 0] - c[0], world[:, 1] - c[1]) < r
        if inside.sum() < 5:
            continue
        ground = np.percentile(world[inside, 2], 10)
        keep &= ~(inside & (world[:, 2] > ground + 0.5))
    added = []
    for _ in range(rng.integers(1, 21)):
        c = world[rng.integers(len(world))]
        size = rng.uniform(2, 12, 2)
        height = rng.uniform(1.5, 8)
        # The top and two sides of a box standing on the point picked (what a sensor above sees).
        u, v = np.meshgrid(np.arange(0, size[0], 0.5), np.arange(0, size[1], 0.5))
        top = np.column_stack([u.ravel(), v.ravel(), np.full(u.size, height)])
        h = np.arange(0, height, 0.5)
        su, sh = np.meshgrid(np.arange(0, size[0], 0.5), h)
        side = np.column_stack([su.ravel(), np.zeros(su.size), sh.ravel()])
        box = np.concatenate([top, side]) - [size[0] / 2, size[1] / 2, 0.0] + c
        added.append(box)
    out = world[keep]
    low = out[:, 2] < np.percentile(out[:, 2], 30)  # the ground, roughly: snow or long grass on it
    out[low, 2] += rng.uniform(0.0, 0.4) * (rng.random(int(low.sum())) if rng.random() < 0.5 else 1.0)
    if added:
        out = np.concatenate([out, *added])
    return ((out - pose[:3, 3]) @ pose[:3, :3]).astype(np.float32)


def _skew(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The scan as an undeskewed sweep: each point taken at the time its azimuth about the spin
    axis (the sensor's x axis, as mounted on the benchmark's drones) is swept."""
    az = np.arctan2(points[:, 2], points[:, 1])
    times = (az + np.pi) / (2 * np.pi) * 0.1
    speed = rng.uniform(3, 15)
    heading = rng.uniform(0, 2 * np.pi)
    yaw = math.radians(rng.uniform(10, 60)) * rng.choice([-1.0, 1.0])
    motion = SweepMotion((0.0, 0.0, yaw), (speed * math.cos(heading), speed * math.sin(heading), 0.0))
    rot, trans = sweep_poses(times, motion)
    # What the sensor measured: the frame-0 point seen from the sensor at its own time.
    return np.einsum("nji,nj->ni", rot, points.astype(np.float64) - trans).astype(np.float32)


def perturb(frame: Any, rng: np.random.Generator, kinds: tuple[str, ...] | None = None) -> PerturbedFrame:
    """One perturbed copy of a frame: one to three of ``KINDS`` drawn at random unless given."""
    if kinds is None:
        k = rng.integers(1, 4)
        kinds = tuple(KINDS[i] for i in sorted(rng.permutation(len(KINDS))[:k]))
    bad = set(kinds) - set(KINDS)
    if bad:
        raise ValueError(f"unknown perturbations {sorted(bad)}; expected some of {KINDS}")
    pose = np.asarray(frame.pose, dtype=np.float64)
    points = np.asarray(frame.points, dtype=np.float32)
    g = getattr(frame, "gravity", None)
    down = pose[:3, :3].T @ np.array([0.0, 0.0, -1.0]) if g is None else np.asarray(g, np.float64)
    sigma = float(getattr(frame, "gravity_sigma_deg", 0.3))
    if "changes" in kinds:
        points = _changes(points, pose, rng)
    if "motion" in kinds:
        points = _skew(points, rng)
    if "sparse" in kinds:
        points = points[rng.random(len(points)) > rng.uniform(0.4, 0.8)]
    if "imu" in kinds:
        down, sigma = _tilt(down, rng.uniform(0.5, 5.0), rng), 0.3
    out = PerturbedFrame(points, pose, down, sigma, int(getattr(frame, "index", 0)))
    return replace(out, perturbation="+".join(kinds))
