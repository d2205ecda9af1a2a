"""Service settings: pydantic-settings with the `SOAR_` env prefix; CLI flags override.

Read through `get_settings()` (cached, never at import time) so tests build their own.
"""

from __future__ import annotations

import importlib.resources
import json
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


def bundled_map_store() -> Path:
    """The map store shipped inside the `soar` package (holds the demo map)."""
    return Path(str(importlib.resources.files("soar") / "assets" / "maps"))


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SOAR_", extra="forbid")

    host: str = "127.0.0.1"
    grpc_port: int = Field(50051, ge=0, le=65535)
    http_port: int = Field(8080, ge=0, le=65535)
    enable_grpc: bool = True
    enable_http: bool = True

    # None: the bundled store, whose maps are then all preloaded (`soar serve` with no config).
    map_store: Path | None = None
    # map_id -> version to serve instead of the newest valid one.
    pinned: dict[str, str] = Field(default_factory=dict)
    # Maps loaded and warmed before /readyz says ready (None: every map of the bundled store).
    preload: list[str] | None = None
    memory_budget_mb: float = Field(2048.0, gt=0)
    reload_interval_s: float = Field(30.0, ge=0)  # 0 disables polling

    pool_size: int = Field(2, ge=1)
    # onnxruntime threads per map session; 0: the cores shared out among the workers (at least
    # 1), so pool_size workers do not oversubscribe them (on 2 cores 2 workers x 1 thread served
    # 37 loc/s at 16 clients, 1 worker x 2 threads 18: bench/results/fleet.json).
    ort_threads: int = Field(0, ge=0)
    # Requests that may wait for a worker; beyond pool + queue a request is refused at once.
    queue_size: int = Field(8, ge=0)
    # Scans of one stream in flight at once.
    stream_concurrency: int = Field(2, ge=1)
    # Open LocalizeStream calls: in total and per client connection. An idle stream costs
    # memory (tens of kB), not a thread; past either limit a new stream is RESOURCE_EXHAUSTED.
    max_streams: int = Field(4096, ge=1)
    max_streams_per_connection: int = Field(1024, ge=1)
    # Concurrent requests' head inputs wait up to this long to run as one ONNX batch (0: off).
    # Off by default: with the compiled route a request's head is 8-15 ms of 20-30, and waiting to
    # batch cost more than it saved (idle, 2 workers x 1 thread, 16 clients: 44.4 loc/s with 2 ms
    # batching, 58.0 without; bench/results/fleet.json).
    head_batch_wait_ms: float = Field(0.0, ge=0)
    # Threads that decode and check scans off the gRPC event loop (the map's work has its pool).
    decode_threads: int = Field(2, ge=1)
    # A stream's own pose prior (its last LOCALIZED fix): sigma = track_sigma_m + speed x age,
    # heading sigma 5 deg + yaw rate x age; older than track_max_age_s: none (global search).
    track_sigma_m: float = Field(5.0, gt=0)
    track_speed_mps: float = Field(20.0, ge=0)
    track_yaw_rate_dps: float = Field(45.0, ge=0)
    track_max_age_s: float = Field(10.0, ge=0)
    # Calls without a deadline get the default; longer client deadlines are cut to the max.
    default_deadline_s: float = Field(10.0, gt=0)
    max_deadline_s: float = Field(60.0, gt=0)
    # A raw os1-128 scan is 131072 points * 12 B = 1.5 MB: 4 MB leaves room for slack and JSON.
    max_message_mb: float = Field(4.0, gt=0)
    min_points: int = Field(1, ge=1)
    max_points: int = Field(400_000, ge=1)
    # Points the map sees after the voxel reduction to its voxel size; a scan that occupies
    # more voxels is refused (413 / RESOURCE_EXHAUSTED) instead of taking gigabytes.
    max_scan_voxels: int = Field(60_000, ge=1)

    # HTTP connections: a client that is slow to send headers or body, or idles on a
    # keep-alive connection, is cut off; past max_connections new ones get a 503 at once.
    header_timeout_s: float = Field(10.0, gt=0)
    body_timeout_s: float = Field(30.0, gt=0)
    keepalive_timeout_s: float = Field(5.0, gt=0)
    max_connections: int = Field(256, ge=1)

    admin_token: str = ""  # empty: admin calls are refused
    log_format: Literal["json", "text"] = "json"
    log_level: str = "INFO"
    shutdown_grace_s: float = Field(10.0, ge=0)
    # On SIGTERM /readyz answers 503 "draining" (and gRPC health NOT_SERVING) for this long
    # while both listeners still accept, so a load balancer sees it before connections fail.
    drain_delay_s: float = Field(5.0, ge=0)

    @field_validator("pinned", mode="before")
    @classmethod
    def _parse_pins(cls, value: object) -> object:
        # Accept "a=v1,b=v2" (flags, env) besides a JSON object or a dict.
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("{"):
                return json.loads(text)
            return parse_pins([p for p in text.split(",") if p.strip()])
        return value

    @field_validator("preload", mode="before")
    @classmethod
    def _parse_preload(cls, value: object) -> object:
        if isinstance(value, str) and not value.strip().startswith("["):
            return [p.strip() for p in value.split(",") if p.strip()]
        return value

    @property
    def store(self) -> Path:
        return self.map_store if self.map_store is not None else bundled_map_store()

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * 1024 * 1024)

    def preload_ids(self, available: list[str]) -> list[str]:
        if self.preload is None:
            return list(available) if self.map_store is None else []
        if self.preload == ["*"]:
            return list(available)
        return list(self.preload)


def parse_pins(items: list[str]) -> dict[str, str]:
    """`["demo=20261214T021500Z", ...]` -> {"demo": "20261214T021500Z"}."""
    pins: dict[str, str] = {}
    for item in items:
        map_id, sep, version = item.strip().partition("=")
        if not sep or not map_id or not version:
            raise ValueError(f"pin {item!r} is not MAP_ID=VERSION")
        pins[map_id.strip()] = version.strip()
    return pins


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
