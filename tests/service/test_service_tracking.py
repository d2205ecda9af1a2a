"""Tracking served: the demo map over gRPC, a pose prior per request and a stream that
tracks its own fixes; the answer's mode says which search gave the pose."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from support.service import running_service

from soar.assets import demo_scans_dir, maps_store_dir
from soar.data.sequence import open_sequence
from soar_client import Client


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


@pytest.mark.slow
def test_replay_streams_a_recording_and_writes_its_plot(service: Any, tmp_path: Any, capsys: Any) -> None:
    import json

    from soar_client.cli import main

    plot = tmp_path / "replay.png"
    argv = ["--target", service.grpc_target, "--timeout", "60", "replay", str(demo_scans_dir())]
    code = main([*argv, "--map", "demo", "--rate", "max", "--plot", str(plot), "--json"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert code == 0
    rows, summary = lines[:-1], lines[-1]["summary"]
    assert len(rows) == 8 and all(r["status"] == "localized" and r["error_m"] < 0.5 for r in rows)
    assert summary["scans"] == 8 and summary["success_rate"] == 1.0 and summary["latency_p50_ms"] > 0
    assert sum(summary["modes"].values()) == 8
    assert plot.stat().st_size > 1000 and summary["plot"] == str(plot)


@pytest.mark.slow
def test_async_client_sends_the_prior_and_per_scan_gravity(service: Any) -> None:
    import asyncio

    from soar_client import AsyncClient

    seq = open_sequence(demo_scans_dir())
    a, b = seq[0], seq[1]

    async def run() -> tuple[Any, list[Any]]:
        async with AsyncClient(service.grpc_target, timeout=60) as client:
            near = await client.localize(
                "demo", a.points, gravity=a.gravity, pose_prior=a.pose[:3, 3] + 15.0, pose_sigma_m=15
            )
            scans = [("a", a.points, (a.gravity, 0.3)), ("b", b.points, b.gravity)]
            items = [it async for it in client.localize_stream("demo", scans, window=1)]
        return near, items

    near, items = asyncio.run(run())
    assert near.mode == "tracking" and np.linalg.norm(near.translation - a.pose[:3, 3]) < 0.5
    by_id = {it.request_id: it.result for it in items}
    assert by_id["a"].gravity_source == by_id["b"].gravity_source == "request"
    assert np.linalg.norm(by_id["b"].translation - b.pose[:3, 3]) < 0.5


@pytest.mark.slow
def test_a_hovering_stream_without_imu_gravity_stays_localized_and_a_flipped_heading_searches(
    service: Any,
) -> None:
    # The scan's own gravity only: a hovering drone's fixes (the same scan again) are tracking
    # answers a centimetre apart, each LOCALIZED, not UNCERTAIN; a heading prior 180 degrees off
    # is not taken as tracking (the global search answers it, rightly).
    frame = open_sequence(demo_scans_dir())[3]
    truth = frame.pose[:3, 3]
    heading = float(np.degrees(np.arctan2(frame.pose[1, 0], frame.pose[0, 0])))
    with Client(service.grpc_target, timeout=60) as client:
        items = list(client.localize_stream("demo", [frame.points] * 5, window=1))
        flipped = client.localize(
            "demo",
            frame.points,
            pose_prior=truth,
            pose_sigma_m=3,
            pose_yaw_deg=heading + 180,
            pose_yaw_sigma_deg=5,
        )
    results = [it.result for it in items]
    assert all(r is not None for r in results)
    assert [r.mode for r in results] == ["global"] + ["tracking"] * 4
    assert all(r.status == "localized" and r.gravity_source == "scan" for r in results)
    assert all(np.linalg.norm(r.translation - truth) < 0.5 for r in results)
    assert flipped.mode == "global" and flipped.status == "localized"
    assert np.linalg.norm(flipped.translation - truth) < 0.5
