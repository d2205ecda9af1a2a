"""The drone client against the real SOAR service on loopback (a tiny real map package),
directly and through a TCP proxy that cuts and restores the link; and the CLI end to end."""

from __future__ import annotations

import asyncio
import json
import threading
from collections import Counter

import numpy as np
import pytest

from soar_client import AsyncClient, BadScanError, Client, UnknownMapError
from soar_client.cli import main as cli_main
from soar_client.link import Backoff
from soar_client.pointfiles import write_pcd
from soar_client.testing import LinkProxy

FAST = Backoff(base_s=0.05, cap_s=0.3)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    from support.maps import make_tiny_map
    from support.service import running_service

    store = tmp_path_factory.mktemp("store")
    make_tiny_map(store, "tiny")
    with running_service(store) as svc:
        yield svc


@pytest.fixture
def proxy(service):
    port = int(service.grpc_target.rsplit(":", 1)[1])
    with LinkProxy(port) as p:
        yield p


def scan(n: int = 3000, seed: int = 0) -> np.ndarray:
    from support.service import synthetic_points

    return synthetic_points(n, seed)


def _exactly_once(items, ids) -> None:
    got = Counter(it.request_id for it in items)
    assert set(got) == set(ids), f"missing {set(ids) - set(got)}"
    assert max(got.values()) == 1, "duplicate answers"


def test_localize_against_the_service(proxy) -> None:
    with Client(proxy.target, timeout=10.0) as c:
        maps = c.list_maps()
        assert [m.map_id for m in maps] == ["tiny"]
        info = c.get_map("tiny")
        assert info.voxel_size_m == pytest.approx(0.5) and info.max_range_m > info.min_range_m
        pts = scan()
        res = c.localize("tiny", pts, request_id="svc-1")
        assert res.request_id == "svc-1" and res.map_id == "tiny" and res.map_version == info.version
        assert res.pose.shape == (4, 4) and np.allclose(res.pose[3], [0, 0, 0, 1])
        assert np.isclose(np.linalg.norm(res.quaternion), 1.0) or not res.success
        assert 0.0 <= res.confidence <= 1.0 and 0.0 <= res.inlier_ratio <= 1.0
        assert 0 < res.num_points <= len(pts) and res.timings.total_ms > 0
        assert 0 < res.bytes_sent <= proxy.bytes_up
        raw = c.localize("tiny", pts, encoding="raw-f32", prepare=False)
        assert raw.num_points == len(pts) and raw.bytes_sent > 3 * res.bytes_sent
        assert c.health() == "SERVING"
        with pytest.raises(UnknownMapError):
            c.localize("no-such-map", pts)
        with pytest.raises(BadScanError):
            c.localize("tiny", pts[:5], prepare=False)  # fewer points than the map accepts


def test_unary_retry_through_a_drop(proxy) -> None:
    with Client(proxy.target, timeout=10.0, retries=30, backoff=FAST) as c:
        c.localize("tiny", scan())
        proxy.down()
        threading.Timer(0.4, proxy.restore).start()
        assert c.localize("tiny", scan(seed=1)).map_id == "tiny"
        assert proxy.connections_total >= 2


def test_stream_resumes_after_cuts(proxy) -> None:
    ids = [f"c{i}" for i in range(12)]
    items = []
    with Client(proxy.target, timeout=10.0, retries=30, backoff=FAST) as c:
        for it in c.localize_stream("tiny", [(r, scan(2000, i)) for i, r in enumerate(ids)], window=4):
            items.append(it)
            if len(items) in (3, 7):
                proxy.cut()
            if len(items) == 9:
                proxy.down()
                threading.Timer(0.3, proxy.restore).start()
    _exactly_once(items, ids)
    assert all(it.ok for it in items), [str(it.error) for it in items if not it.ok]
    assert proxy.connections_total >= 4


def test_async_client_against_the_service(proxy) -> None:
    async def main() -> None:
        async with AsyncClient(proxy.target, timeout=10.0, retries=30, backoff=FAST) as c:
            res = await c.localize("tiny", scan(), request_id="a-svc")
            assert res.request_id == "a-svc" and res.map_id == "tiny"
            ids = [f"ac{i}" for i in range(8)]
            items = []
            async for it in c.localize_stream(
                "tiny", [(r, scan(2000, i)) for i, r in enumerate(ids)], window=3
            ):
                items.append(it)
                if len(items) == 3:
                    proxy.cut()
            _exactly_once(items, ids)
            assert all(it.ok for it in items)

    asyncio.run(main())


def test_cli_maps_localize_and_stream(service, tmp_path, capsys) -> None:
    target = ["--target", service.grpc_target, "--timeout", "10"]
    assert cli_main([*target, "maps", "--json"]) == 0
    assert [m["map_id"] for m in json.loads(capsys.readouterr().out)] == ["tiny"]
    assert cli_main([*target, "maps"]) == 0
    assert "tiny" in capsys.readouterr().out

    npy = tmp_path / "one.npy"
    np.save(npy, scan())
    rc = cli_main([*target, "localize", "--map", "tiny", str(npy), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert (
        rc == {"localized": 0, "uncertain": 4}.get(out["status"], 3)
        and out["map_id"] == "tiny"
        and len(out["pose"]) == 4
    )
    pcd = tmp_path / "one.pcd"
    write_pcd(pcd, scan(seed=2))
    rc = cli_main([*target, "localize", "--map", "tiny", str(pcd)])
    text = capsys.readouterr().out
    assert rc in (0, 3, 4) and "translation" in text and "bytes sent" in text

    organized = tmp_path / "organized.npy"
    el = np.deg2rad(np.linspace(-30, -5, 16))[:, None]
    az = (2 * np.pi * np.arange(256) / 256)[None]
    rays = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1)
    np.save(organized, (rays * (45.0 / -rays[..., 2:3])).astype(np.float32))  # a flat ground 45 m below
    assert cli_main([*target, "localize", "--map", "tiny", str(organized), "--json"]) in (0, 3)
    assert json.loads(capsys.readouterr().out)["encoding"] == "range-image"

    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(4):
        np.save(scans / f"{i:06d}.npy", scan(2000, i))
    rc = cli_main([*target, "stream", "--map", "tiny", str(scans), "--json"])
    captured = capsys.readouterr()
    lines = [json.loads(x) for x in captured.out.splitlines()]
    summary = lines[-1]["summary"]
    assert rc == 0 and summary["answered"] == 4 and summary["errors"] == 0
    assert sorted(x["request_id"] for x in lines[:-1]) == ["000000", "000001", "000002", "000003"]
    assert summary["bytes_sent"] > 0 and summary["latency_p99_ms"] >= summary["latency_p50_ms"] > 0
    assert "4/4" in captured.err  # the progress bar

    assert cli_main([*target, "localize", "--map", "tiny", str(tmp_path / "missing.pcd")]) == 1
    assert "error" in capsys.readouterr().err
    assert cli_main([*target, "localize", "--map", "nope", str(npy)]) == 1
    assert "NOT_FOUND" in capsys.readouterr().err
    assert cli_main([*target, "stream", "--map", "tiny", str(tmp_path / "empty-dir")]) == 1
