"""Tracking served: the demo map over gRPC, a pose prior per request and a stream that
tracks its own fixes; the answer's mode says which search gave the pose."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from soar.assets import demo_scans_dir, maps_store_dir
from soar.data.sequence import open_sequence
from soar_client import Client
from soar_service.testing import running_service


@pytest.fixture(scope="module")
def service() -> Iterator[Any]:
    with running_service(maps_store_dir(), preload=["demo"]) as svc:
        assert svc.registry.wait_ready(120)
        yield svc


@pytest.mark.slow
def test_unary_prior_tracks_and_a_stream_tracks_its_own_fixes(service: Any) -> None:
    seq = open_sequence(demo_scans_dir())
    frame = seq[2]
    truth = frame.pose[:3, 3]
    with Client(service.grpc_target, timeout=60) as client:
        near = client.localize(
            "demo",
            frame.points,
            gravity=frame.gravity,
            pose_prior=truth + np.array([20.0, 20.0, 0.0]),
            pose_sigma_m=15,
        )
        assert near.mode == "tracking" and near.status == "localized"
        assert np.linalg.norm(near.translation - truth) < 0.5
        far = client.localize(
            "demo",
            frame.points,
            gravity=frame.gravity,
            pose_prior=truth + np.array([300.0, 0.0, 0.0]),
            pose_sigma_m=15,
        )
        assert far.mode == "global" and far.status == "localized"
        # The bundled scans are 14 s apart: a stream's fix would be too old, so the same scan
        # twice stands in for two scans a moment apart.
        items = list(
            client.localize_stream("demo", [frame.points, frame.points], gravity=frame.gravity, window=1)
        )
    modes = [it.result.mode for it in items if it.result is not None]
    assert modes == ["global", "tracking"]
