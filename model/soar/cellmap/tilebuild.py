"""Building a tiled map: plan tiles over the training flights, build each tile as a cell map
of its own (in parallel: a local process pool, or one Kubernetes pod per tile), assemble.

    plan      a grid of tiles over the training positions (``soar.tiles.plan_tiles``); the same
              flights give the same plan, so pods that each plan for themselves agree
    tiles     every tile: ``build_cell_map`` on the frames flown within its bounds plus the
              overlap, without test evaluation, staged as ``STAGING/<tile>/<map_id>/<version>``
    assemble  the staged tiles into one ``STORE/<map_id>/<version>`` (``write_tiled_package``),
              evaluated as a whole on the test flights (every tile searched: no prior)

A tile's training is seeded like any build, so a tile does not depend on which worker or
pod built it, nor on how many ran beside it.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import replace
from functools import partial
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from soar.cellmap.build import CellBuildOptions
from soar.tiles import Tile

LOCK_FILE = "assemble.lock"


def flight_positions(scene: Path, seqs: list[str]) -> np.ndarray:
    """(N, 2) horizontal positions of every frame of the sequences."""
    from soar.data.sequence import open_sequence

    return np.concatenate([open_sequence(scene / s).poses[:, :2, 3] for s in seqs])


def build_tile(
    scene: Path,
    tile: Tile,
    map_id: str,
    train_seqs: list[str],
    opts: CellBuildOptions,
    staging: Path,
    load: Callable[..., Any],
) -> Path:
    """One tile's cell map, staged under ``staging/<tile>``; returns its version directory.

    ``load`` is the serving loader (``soar.mappkg.load_map``), passed in as to ``build_cell_map``."""
    from soar.cellmap.build import build_cell_map

    tile_opts = replace(opts, region=tile.trained_bounds)
    work = staging / ".work" / tile.name
    path, _, _ = build_cell_map(
        scene, staging / tile.name, map_id, train_seqs, [], tile_opts, work, load=load
    )
    return path


def staged_tile(staging: Path, tile: Tile, map_id: str) -> Path | None:
    """The newest staged version of a tile, or None."""
    from soar.package import list_versions

    versions = list_versions(staging / tile.name, map_id)
    return staging / tile.name / map_id / versions[-1] if versions else None


def build_tiles(
    scene: Path,
    tiles: list[Tile],
    map_id: str,
    train_seqs: list[str],
    opts: CellBuildOptions,
    staging: Path,
    load: Callable[..., Any],
    workers: int = 1,
) -> list[Path]:
    """Every tile, ``workers`` at a time in separate processes (spawned: torch and fork mix badly).

    The head's threads are shared out among the workers (``worker_threads``): two 2-thread
    trainings on 2 cores ran at a fifth of one's speed each (1.2 s a step against 0.15 s), the
    threads spinning against each other; split, the pool trains as fast as one build and runs
    the single-threaded phases (descriptors, calibration) side by side."""
    if workers <= 1 or len(tiles) == 1:
        return [build_tile(scene, t, map_id, train_seqs, opts, staging, load) for t in tiles]
    threads = worker_threads(opts.training.threads, workers)
    split = replace(opts, training=replace(opts.training, threads=threads))
    build = partial(
        build_tile, scene, map_id=map_id, train_seqs=train_seqs, opts=split, staging=staging, load=load
    )
    with (
        _thread_env(threads),
        ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool,
    ):
        return list(pool.map(build, tiles))


def worker_threads(threads: int, workers: int) -> int:
    """A pool worker's share of the head's training threads: ``threads // workers``, at least one.
    It follows from the command (not the machine's cores), so the same command trains the same
    weights on any machine; the manifest records it (``training.fit.threads``)."""
    return max(1, threads // max(1, workers))


@contextmanager
def _thread_env(threads: int) -> Iterator[None]:
    """The pool's processes inherit these at spawn: numpy's BLAS, OpenMP and onnxruntime use
    ``threads`` each instead of every core."""
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "SOAR_ORT_THREADS")
    old = {n: os.environ.get(n) for n in names}
    os.environ.update({n: str(threads) for n in names})
    try:
        yield
    finally:
        for n, v in old.items():
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v


def assemble(
    store: Path,
    map_id: str,
    tiles: list[Tile],
    packages: list[Path],
    scene: Path | None,
    test_seqs: list[str],
    opts: CellBuildOptions,
    work: Path,
    record: dict[str, Any],
    timings: dict[str, float],
    load: Callable[..., Any],
) -> tuple[Path, dict[str, Any]]:
    """The staged tiles as one map: drafted, evaluated on the test flights, written to the store."""
    from soar.buildsteps import Phase, flat_metrics
    from soar.data.sequence import open_sequence
    from soar.evaluate import run_evaluation
    from soar.package import SCHEMA_VERSION, read_manifest
    from soar.tiles import write_tiled_package

    first = read_manifest(packages[0])
    manifest: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "map_id": map_id,
        "version": "",
        **{k: first[k] for k in ("geometry", "descriptors", "ransac", "confidence", "sensor", "limits")},
        "training": record,
        "metrics": {},
    }
    summary: dict[str, Any] = {"sequences": {}}
    with tempfile.TemporaryDirectory() as tmp:
        draft = write_tiled_package(Path(tmp), manifest, zip(tiles, packages, strict=True))
        if scene is not None and test_seqs:
            with Phase(timings, "evaluate"):
                model = load(draft, cache_size=len(tiles))
                seqs = [open_sequence(scene / s) for s in test_seqs]
                summary = run_evaluation(model, seqs, work / "eval", every=opts.eval_every, gravity="imu")
        manifest["metrics"] = flat_metrics(summary) if summary["sequences"] else {}
        manifest["evaluation"] = {
            "sequences": test_seqs,
            "every": opts.eval_every,
            "gravity": "imu",
            "pose_prior": None,  # every tile searched
            "per_sequence": summary["sequences"],
        }
        manifest["build_seconds"] = dict(timings)
        path = write_tiled_package(store, manifest, zip(tiles, packages, strict=True))
    return path, summary


def plan_record(tiles: list[Tile], size: float, overlap: float, workers: int) -> dict[str, Any]:
    return {
        "method": "tiles",
        "tile_size_m": size,
        "overlap_m": overlap,
        "workers": workers,
        "tiles": [t.to_dict() for t in tiles],
    }


def claim_assembly(staging: Path) -> bool:
    """True for the one caller that may assemble (an Indexed Job's pods race for it)."""
    try:
        fd = os.open(staging / LOCK_FILE, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    os.close(fd)
    return True
