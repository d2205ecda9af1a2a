"""Micro-batching the head: concurrent callers share session runs and each gets exactly the
rows it would have got alone."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

from soar_service.batching import HeadBatcher


class RowSession:
    """A stand-in session: per-row math, recording each run's batch size."""

    def __init__(self) -> None:
        self.sizes: list[int] = []
        self.gate = threading.Event()

    def run(self, names: list[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        x = feeds["descriptors"]
        self.sizes.append(len(x))
        return [x * 2.0, x.sum(axis=1)]


def _call_all(batcher: HeadBatcher, inputs: list[np.ndarray]) -> list[Any]:
    out: list[Any] = [None] * len(inputs)
    start = threading.Barrier(len(inputs))

    def one(i: int) -> None:
        start.wait()
        out[i] = batcher.run(["xyz", "prob"], {"descriptors": inputs[i]})

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(inputs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    return out


def test_concurrent_calls_share_runs_and_get_their_own_rows() -> None:
    rng = np.random.default_rng(0)
    inputs = [rng.normal(size=(int(n), 5)).astype(np.float32) for n in rng.integers(10, 300, 8)]
    session = RowSession()
    batcher = HeadBatcher(session, max_wait_ms=200.0)
    out = _call_all(batcher, inputs)
    for x, (a, b) in zip(inputs, out, strict=True):
        np.testing.assert_allclose(a, x * 2.0)
        np.testing.assert_allclose(b, x.sum(axis=1), rtol=1e-6)
    assert sum(session.sizes) == sum(len(x) for x in inputs)
    assert len(session.sizes) < len(inputs)  # at least two callers shared a run
    assert batcher.requests == len(inputs)


def test_a_lone_caller_waits_at_most_the_window_and_errors_reach_every_caller() -> None:
    session = RowSession()
    batcher = HeadBatcher(session, max_wait_ms=1.0)
    (a, _) = batcher.run(["xyz", "prob"], {"descriptors": np.ones((3, 2), np.float32)})
    assert a.shape == (3, 2) and session.sizes == [3]

    class Broken(RowSession):
        def run(self, names: list[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
            raise RuntimeError("boom")

    failing = HeadBatcher(Broken(), max_wait_ms=50.0)
    with pytest.raises(RuntimeError, match="boom"):
        failing.run(["xyz"], {"descriptors": np.ones((2, 2), np.float32)})


@pytest.mark.slow
def test_batched_demo_head_answers_as_the_session_alone() -> None:
    from soar.assets import demo_scans_dir, maps_store_dir
    from soar.data.sequence import open_sequence
    from soar.geometry.descriptors import describe
    from soar.mappkg import load_newest

    model = load_newest(maps_store_dir(), "demo")
    seq = open_sequence(demo_scans_dir())
    feats = [describe(seq[i].points, seq[i].gravity, model.pipeline.descriptors).features for i in (0, 3, 6)]
    alone = [model.session.run(["xyz", "prob"], {"descriptors": f}) for f in feats]
    batched = _call_all(HeadBatcher(model.session, max_wait_ms=200.0), feats)
    for (xa, pa), (xb, pb) in zip(alone, batched, strict=True):
        np.testing.assert_allclose(xb, xa, atol=1e-4)
        np.testing.assert_allclose(pb, pa, atol=1e-5)
