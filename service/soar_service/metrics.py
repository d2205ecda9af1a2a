"""Prometheus metrics of one service instance (its own CollectorRegistry, so several
instances in one process, as in tests, never collide)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector, generate_latest

from soar_client.names import is_map_id
from soar_client.results import LocalizeResult
from soar_service.registry import MapRegistry

STAGE_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
STAGES = ("decode", "queue", "preprocess", "inference", "solver", "total")


class ServiceMetrics:
    def __init__(self, registry: MapRegistry) -> None:
        self.prom = CollectorRegistry()
        ProcessCollector(registry=self.prom)  # process_resident_memory_bytes and friends
        self.requests = Counter(
            "soar_requests",
            "Localization requests by map, status code and transport",
            ["map_id", "code", "transport"],
            registry=self.prom,
        )
        self.stage = Histogram(
            "soar_stage_seconds", "Time spent per stage", ["stage"], buckets=STAGE_BUCKETS, registry=self.prom
        )
        self.inlier_ratio = Histogram(
            "soar_inlier_ratio",
            "RANSAC inlier ratio of answered requests",
            buckets=tuple(i / 10 for i in range(1, 11)),
            registry=self.prom,
        )
        loaded = Gauge("soar_loaded_maps", "Maps loaded in memory", registry=self.prom)
        loaded.set_function(lambda: len(registry.loaded_ids()))
        mem = Gauge("soar_maps_memory_bytes", "Estimated memory of the loaded maps", registry=self.prom)
        mem.set_function(registry.memory_bytes)
        self.open_streams = Gauge(
            "soar_open_streams", "LocalizeStream calls open now (idle ones included)", registry=self.prom
        )
        self._known = registry

    def track_executor(self, executor: object) -> None:
        """The replica's load as the HPA can scale on it: admitted jobs per worker (1.0 = every
        worker busy, above 1 = a queue), and the refusals so far."""
        pool = max(1, int(getattr(executor, "pool_size", 1)))
        load = Gauge(
            "soar_worker_load",
            "Localizations admitted (running + queued) per worker; 1 = every worker busy",
            registry=self.prom,
        )
        load.set_function(lambda: getattr(executor, "in_flight", 0) / pool)
        refused = Gauge(
            "soar_refused_total", "Localizations refused at once (pool and queue full)", registry=self.prom
        )
        refused.set_function(lambda: float(getattr(executor, "refused", 0)))

    def track_streams(self, streams: object) -> None:
        """Report the gRPC server's open streams (a StreamLimits) on /metrics."""
        self.open_streams.set_function(lambda: float(getattr(streams, "open_streams", 0)))

    def observe(self, transport: str, map_id: str, code: str, outcome: LocalizeResult | None) -> None:
        # Label only ids that name a map in the store, so random ids cannot grow the series.
        label = map_id if is_map_id(map_id) and code != "NOT_FOUND" else "_other"
        self.requests.labels(map_id=label, code=code, transport=transport).inc()
        if outcome is not None:
            for stage in STAGES:
                self.stage.labels(stage=stage).observe(getattr(outcome.timings, f"{stage}_ms") / 1000.0)
            self.inlier_ratio.observe(outcome.inlier_ratio)

    def render(self) -> bytes:
        return generate_latest(self.prom)
