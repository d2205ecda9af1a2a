"""Runs gRPC and REST in one process over one registry and one worker pool.

`Service.start()` binds and starts both front ends (uvicorn in a thread on a socket bound
here, so port 0 works); `Service.stop()` drains: readiness goes false while both listeners
still accept for `drain_delay_s` (a load balancer sees /readyz 503 before connections fail),
then gRPC stops accepting and waits `grace` for calls in flight, uvicorn finishes its open
requests, then the pool.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import sys
import threading
import time

import uvicorn
from fastapi import FastAPI

from soar_service import memory
from soar_service.executor import AdmissionExecutor
from soar_service.grpc_server import GrpcRunner, client_host
from soar_service.http_protocol import protocol_for
from soar_service.localizer import Localizer
from soar_service.metrics import ServiceMetrics
from soar_service.registry import MapRegistry
from soar_service.rest_app import create_app
from soar_service.settings import Settings

log = logging.getLogger("soar_service.server")


def build_registry(settings: Settings) -> MapRegistry:
    return MapRegistry(
        settings.store,
        pinned=settings.pinned,
        memory_budget_bytes=int(settings.memory_budget_mb * 1024 * 1024),
        reload_interval_s=settings.reload_interval_s,
        head_batch_wait_ms=settings.head_batch_wait_ms,
        head_batch_callers=settings.pool_size,
        ort_threads=settings.ort_threads or max(1, (os.cpu_count() or 1) // settings.pool_size),
    )


class Service:
    def __init__(self, settings: Settings) -> None:
        if not (settings.enable_grpc or settings.enable_http):
            raise ValueError("both gRPC and HTTP are disabled: nothing to serve")
        self.settings = settings
        memory.tune_malloc()  # before the first scan: freed request memory must leave the process
        self.registry = build_registry(settings)
        self.executor = AdmissionExecutor(settings.pool_size, settings.queue_size)
        self.metrics = ServiceMetrics(self.registry)
        self.metrics.track_executor(self.executor)
        # One call path for both front ends: one Localizer (its call log, metrics, fleet view).
        self.localizer = Localizer(settings, self.registry, self.executor, self.metrics)
        self.grpc: GrpcRunner | None = None
        self.grpc_port: int | None = None
        self.http_port: int | None = None
        self._uvicorn: uvicorn.Server | None = None
        self._http_thread: threading.Thread | None = None
        self.http_socket: socket.socket | None = None
        self.app: FastAPI | None = None
        self._stopped = False

    @property
    def grpc_target(self) -> str:
        return f"{client_host(self.settings.host)}:{self.grpc_port}"

    @property
    def http_url(self) -> str:
        return f"http://{client_host(self.settings.host)}:{self.http_port}"

    def start(self) -> None:
        s = self.settings
        if s.enable_grpc:
            self.grpc = GrpcRunner(self.localizer)
            self.grpc_port = self.grpc.start()
            log.info("gRPC listening on %s:%d", s.host, self.grpc_port)
        if s.enable_http:
            self.app = app = create_app(self.localizer)
            sock = http_listener(s.host, s.http_port)
            self.http_socket = sock
            self.http_port = sock.getsockname()[1]
            config = uvicorn.Config(
                app,
                http=protocol_for(s),  # header/body timeouts, connection cap, JSON errors
                log_config=None,
                access_log=False,  # one structured line per request comes from the app itself
                timeout_graceful_shutdown=max(1, int(s.shutdown_grace_s)),
                timeout_keep_alive=s.keepalive_timeout_s,  # type: ignore[arg-type]
                lifespan="off",
            )
            self._uvicorn = uvicorn.Server(config)
            self._http_thread = threading.Thread(
                target=self._uvicorn.run, kwargs={"sockets": [sock]}, name="soar-http", daemon=True
            )
            self._http_thread.start()
            deadline = time.monotonic() + 10
            while not self._uvicorn.started and self._http_thread.is_alive() and time.monotonic() < deadline:
                time.sleep(0.01)
            if not self._uvicorn.started:
                raise RuntimeError("HTTP server did not start")
            log.info("HTTP listening on %s", self.http_url)
        ids = self.registry.map_ids()
        self.registry.start(s.preload_ids(ids))

    def stop(self, grace: float | None = None) -> None:
        """Drain and stop; safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        grace = self.settings.shutdown_grace_s if grace is None else grace
        log.info("shutting down: draining requests in flight (grace %.1f s)", grace)
        if self.app is not None:
            self.app.state.draining = True
        if self.grpc is not None:
            self.grpc.mark_shutdown()
        if self.settings.drain_delay_s > 0:
            # Still accepting and serving: the load balancer's next probe sees "draining"
            # and stops sending before the listeners close.
            time.sleep(self.settings.drain_delay_s)
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True  # uvicorn drains in its thread while gRPC drains here
        if self.grpc is not None:
            self.grpc.stop(grace)
        if self._http_thread is not None:
            self._http_thread.join(grace + 2)
        self.executor.shutdown(wait=True)
        self.registry.stop()
        log.info("stopped")


def http_listener(host: str, port: int) -> socket.socket:
    """The REST listening socket. Made with proto IPPROTO_TCP (not 0) so asyncio sets
    TCP_NODELAY on every accepted connection: without it a keep-alive response waits ~40 ms
    for the client's delayed ACK (Nagle). Set on the listener too; Linux passes it on."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.bind((host, port))
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def serve(settings: Settings) -> None:
    """Run until SIGTERM or SIGINT, then drain and exit."""
    service = Service(settings)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    service.start()
    try:
        stop.wait()
    finally:
        service.stop()
    exit_now()


def exit_now(code: int = 0) -> None:
    """Leave at once after a drained stop. Interpreter teardown would wait seconds more (gRPC
    core with client connections still open, thread pools joined) for work that is already
    done, and a pod's termination grace is counted to the process's exit, not its log line."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed or broken pipe: nothing to flush
            stream.flush()
    os._exit(code)
