"""The bounded pool that runs inference + RANSAC off the event loop, with admission control.

onnxruntime and numpy release the GIL, so a ThreadPoolExecutor of `pool_size` workers runs
that many scans in parallel. At most `pool_size + queue_size` jobs are admitted; the next one
is refused at once with a retry hint instead of waiting into a timeout. A job still queued
when its deadline passes is dropped unstarted.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

from soar_service.errors import ServiceError, deadline, exhausted

T = TypeVar("T")


class AdmissionExecutor:
    def __init__(self, pool_size: int, queue_size: int) -> None:
        self.pool_size = pool_size
        self.queue_size = queue_size
        self._pool = ThreadPoolExecutor(max_workers=pool_size, thread_name_prefix="soar-worker")
        self._slots = threading.BoundedSemaphore(pool_size + queue_size)
        self._lock = threading.Lock()
        self._admitted = 0
        self._service_s = 0.1  # EWMA of one job's run time, for the retry hint
        self.dropped_unstarted = 0  # jobs whose deadline passed while queued
        self.refused = 0

    @property
    def in_flight(self) -> int:
        with self._lock:
            return self._admitted

    def retry_after_ms(self) -> int:
        # Roughly the time until a slot frees: the backlog divided among the workers.
        with self._lock:
            waves = max(1.0, self._admitted / self.pool_size)
            return max(10, int(1000 * self._service_s * waves))

    def submit(self, fn: Callable[[], T], deadline_at: float | None = None) -> Future[T]:
        """Admit `fn` or raise RESOURCE_EXHAUSTED now; `deadline_at` is time.monotonic()."""
        if not self._slots.acquire(blocking=False):
            with self._lock:
                self.refused += 1
            raise exhausted(
                f"server busy: {self.pool_size} workers and {self.queue_size} queue places taken",
                self.retry_after_ms(),
            )
        with self._lock:
            self._admitted += 1
        try:
            future = self._pool.submit(self._run, fn, deadline_at)
        except RuntimeError as exc:  # pool shut down
            self._release()
            raise ServiceError("UNAVAILABLE", f"server shutting down: {exc}") from exc
        # Released when the future completes in any way, cancellation included, so a caller
        # that gives up (client gone, deadline) can never leak a slot.
        future.add_done_callback(self._done)
        return future

    def _done(self, future: Future) -> None:
        if future.cancelled():  # the caller gave up while it was queued: it never ran
            with self._lock:
                self.dropped_unstarted += 1
        self._release()

    def _run(self, fn: Callable[[], T], deadline_at: float | None) -> T:
        if deadline_at is not None and time.monotonic() >= deadline_at:
            with self._lock:
                self.dropped_unstarted += 1
            raise deadline("deadline exceeded while queued; not started")
        start = time.monotonic()
        try:
            return fn()
        finally:
            took = time.monotonic() - start
            with self._lock:
                self._service_s = 0.8 * self._service_s + 0.2 * took

    def _release(self) -> None:
        with self._lock:
            self._admitted -= 1
        self._slots.release()

    def shutdown(self, wait: bool = True) -> None:
        self._pool.shutdown(wait=wait, cancel_futures=not wait)
