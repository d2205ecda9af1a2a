"""A real service in this process for tests: gRPC and REST on free loopback ports."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from soar_service.server import Service
from soar_service.settings import Settings


@contextmanager
def running_service(store_dir: Path, **settings_overrides: Any) -> Iterator[Service]:
    """Start gRPC + REST over `store_dir`; yields the Service (`.grpc_target`, `.http_url`,
    `.registry`, `.executor`, `.settings`) and stops it cleanly on exit.

    Defaults for tests: loopback, ports 0, no polling, every map preloaded is not assumed
    (preload=[]), text logs. Any Settings field can be overridden.
    """
    values: dict[str, Any] = {
        "map_store": Path(store_dir),
        "host": "127.0.0.1",
        "grpc_port": 0,
        "http_port": 0,
        "reload_interval_s": 0,
        "preload": [],
        "shutdown_grace_s": 5,
    }
    values.update(settings_overrides)
    service = Service(Settings(**values))
    service.start()
    try:
        yield service
    finally:
        service.stop()
