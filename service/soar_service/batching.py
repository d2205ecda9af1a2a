"""Micro-batching of a map's ONNX head across concurrent requests (Triton's dynamic batcher,
in-process and small).

The head reads each anchor's descriptor on its own (an MLP and a top-k per row), so the rows
of several scans can run as one (sum M, dim) batch and be split back without changing any
answer. `HeadBatcher` stands in for the onnxruntime session (`run(outputs, feeds)`): the
first caller of a window becomes its leader, waits at most `max_wait_ms` for others (or
until `max_rows` rows are queued), runs the batch once and hands every caller its slice.
A caller alone pays at most the wait; under load the session runs fewer, larger batches.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class _Job:
    feeds: dict[str, np.ndarray]
    rows: int
    done: threading.Event = field(default_factory=threading.Event)
    outputs: list[np.ndarray] | None = None
    error: BaseException | None = None


class HeadBatcher:
    def __init__(
        self, session: Any, *, max_wait_ms: float = 2.0, max_rows: int = 4096, max_callers: int = 0
    ) -> None:
        self.session = session
        # No more callers can come than run at once (the worker pool): a full window runs now.
        self.max_callers = max_callers
        self.max_wait_s = max(0.0, max_wait_ms) / 1000.0
        self.max_rows = max_rows
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._queue: list[_Job] = []
        self._leader = False
        self.batches = 0  # session runs
        self.requests = 0  # calls served

    def __getattr__(self, name: str) -> Any:  # get_inputs(), get_outputs(), ... of the session
        return getattr(self.session, name)

    def run(self, output_names: list[str], feeds: dict[str, np.ndarray], *args: Any) -> list[np.ndarray]:
        names = sorted(feeds)
        rows = {len(feeds[n]) for n in names}
        if len(rows) != 1 or args:
            return self.session.run(output_names, feeds, *args)  # not row-batchable: as is
        job = _Job(feeds, rows.pop())
        with self._lock:
            self._queue.append(job)
            self._arrived.notify_all()
            lead = not self._leader
            if lead:
                self._leader = True
        if lead:
            self._lead(output_names)
        job.done.wait()
        if job.error is not None:
            raise job.error
        assert job.outputs is not None
        return job.outputs

    def _lead(self, output_names: list[str]) -> None:
        deadline = time.monotonic() + self.max_wait_s
        with self._lock:
            while sum(j.rows for j in self._queue) < self.max_rows:
                if self.max_callers and len(self._queue) >= self.max_callers:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._arrived.wait(left)
            jobs, self._queue = self._queue, []
            self._leader = False  # the next caller leads the next window while this one runs
        try:
            names = sorted(jobs[0].feeds)
            batch = {n: np.concatenate([j.feeds[n] for j in jobs], axis=0) for n in names}
            outs = self.session.run(output_names, batch)
            self.batches += 1
            self.requests += len(jobs)
            start = 0
            for j in jobs:
                j.outputs = [o[start : start + j.rows] for o in outs]
                start += j.rows
        except BaseException as exc:  # every caller of the batch gets the error
            for j in jobs:
                j.error = exc
        finally:
            for j in jobs:
                j.done.set()


def session_wrapper(max_wait_ms: float, max_callers: int = 0) -> Callable[[Any], Any] | None:
    """What puts a HeadBatcher in front of each session a loaded map opens (every tile of a tiled
    map, every reload), or None when micro-batching is off."""
    if max_wait_ms <= 0:
        return None
    return functools.partial(HeadBatcher, max_wait_ms=max_wait_ms, max_callers=max_callers)
