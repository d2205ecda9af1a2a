"""A real service in this process for tests: gRPC and REST on free loopback ports."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from soar_service.server import Service
from soar_service.settings import Settings


@contextmanager
def running_service(store_dir: Path, **settings_overrides: Any) -> Iterator[Service]:
    """Start gRPC + REST over `store_dir`; yields the Service (`.grpc_target`, `.http_url`,
    `.registry`, `.executor`, `.settings`) and stops it cleanly on exit.

    Defaults for tests: loopback, ports 0, no polling, every map preloaded is not assumed
    (preload=[]), no drain delay on stop. Any Settings field can be overridden.
    """
    values: dict[str, Any] = {
        "map_store": Path(store_dir),
        "host": "127.0.0.1",
        "grpc_port": 0,
        "http_port": 0,
        "reload_interval_s": 0,
        "preload": [],
        "shutdown_grace_s": 5,
        "drain_delay_s": 0,
    }
    values.update(settings_overrides)
    service = Service(Settings(**values))
    service.start()
    try:
        yield service
    finally:
        service.stop()


def synthetic_points(n: int = 3000, seed: int = 0) -> np.ndarray:
    """A plausible scan for tests of the wire path: rolling ground 40-50 m below the sensor
    plus a few box walls, (n, 3) float32. Not meant to localize well, only to be processed."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-40.0, 40.0, size=(n, 2))
    z = -45.0 + 2.0 * np.sin(xy[:, :1] / 7.0) + rng.normal(0.0, 0.05, size=(n, 1))
    pts = np.hstack([xy, z])
    walls = rng.random(n) < 0.2
    pts[walls, 2] += rng.uniform(0.0, 15.0, size=int(walls.sum()))
    return pts.astype(np.float32)


def corrupt_copy(version_dir: Path, store: Path, map_id: str, version: str | None = None) -> Path:
    """Copy a valid map version under `store/map_id/` with its model bytes altered, so the
    checksum no longer matches: a map package that must fail validation."""
    version = version or version_dir.name
    dest = Path(store) / map_id / version
    dest.mkdir(parents=True, exist_ok=False)
    manifest = json.loads((version_dir / "manifest.json").read_text())
    manifest["map_id"] = map_id
    manifest["version"] = version
    (dest / "manifest.json").write_text(json.dumps(manifest))
    data = bytearray((version_dir / "model.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (dest / "model.onnx").write_bytes(bytes(data))
    return dest
