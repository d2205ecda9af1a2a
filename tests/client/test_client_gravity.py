"""The client's gravity prior (a down vector, or roll and pitch converted on the drone) from
the sync and async clients and the CLI to the model, and unary retries that ride out a
replica restart within a time budget."""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

import grpc
import numpy as np
import pytest

from soar_client import AsyncClient, Client
from soar_client.cli import main as cli_main
from soar_client.core import Retries
from soar_client.errors import UnavailableError
from soar_client.gravity import down_from_roll_pitch, gravity_message
from soar_client.link import RETRY_BUDGET_S, Backoff
from soar_client.options import ClientOptions


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Any:
    from support.maps import make_tiny_map
    from support.service import running_service

    store = tmp_path_factory.mktemp("store")
    make_tiny_map(store, "tiny")
    with running_service(store, preload=["tiny"]) as svc:
        assert svc.registry.wait_ready(60)
        with svc.registry.lease("tiny") as model:
            inner = model.localize
            svc.priors = []

            def recording(points: Any, **kwargs: Any) -> Any:
                svc.priors.append(kwargs.get("gravity"))
                loc = inner(points, **kwargs)
                loc.gravity_source = "request" if kwargs.get("gravity") is not None else "scan"
                return loc

            model.localize = recording
        yield svc


def scan() -> np.ndarray:
    from support.service import synthetic_points

    return synthetic_points(2000)


@pytest.mark.parametrize("roll, pitch", [(0, 0), (10, 0), (0, -15), (12.5, 7.0), (-30, 45)])
def test_roll_pitch_matches_the_model_convention(roll: float, pitch: float) -> None:
    from soar.geometry.gravity import down_from_roll_pitch as model_down

    assert np.allclose(down_from_roll_pitch(roll, pitch), model_down(roll, pitch), atol=1e-12)
    # Zero roll and pitch: straight down the sensor's -z.
    assert np.allclose(down_from_roll_pitch(0, 0), (0, 0, -1))


def test_gravity_message_checks_what_the_server_would_refuse() -> None:
    assert gravity_message() is None
    msg = gravity_message((0, 0, -9.81), sigma_deg=2)
    assert (msg.down_z, msg.sigma_deg) == (-9.81, 2.0)
    for bad in (dict(gravity=(0, 0, 0)), dict(gravity=(0, 0)), dict(gravity=(0, math.nan, -1))):
        with pytest.raises(ValueError):
            gravity_message(**bad)
    with pytest.raises(ValueError, match="not both"):
        gravity_message((0, 0, -1), (1, 2))
    with pytest.raises(ValueError, match="sigma"):
        gravity_message((0, 0, -1), sigma_deg=91)


def test_sync_client_sends_the_prior(service: Any) -> None:
    with Client(service.grpc_target, timeout=20) as c:
        res = c.localize("tiny", scan(), gravity=(0.0, 0.0, -1.0), gravity_sigma_deg=2.0)
        assert res.gravity_source == "request" and res.to_dict()["gravity_source"] == "request"
        prior = service.priors[-1]
        assert np.allclose(prior.down, (0, 0, -1)) and prior.sigma_deg == 2.0
        res = c.localize("tiny", scan(), roll_pitch_deg=(10.0, -5.0))
        assert np.allclose(service.priors[-1].down, down_from_roll_pitch(10.0, -5.0))
        assert service.priors[-1].sigma_deg == 1.0
        assert c.localize("tiny", scan()).gravity_source == "scan" and service.priors[-1] is None
        items = list(c.localize_stream("tiny", [scan(), scan()], gravity=(0.0, 1.0, 0.0)))
        assert all(it.result.gravity_source == "request" for it in items)
        assert np.allclose(service.priors[-1].down, (0, 1, 0))


def test_async_client_sends_the_prior(service: Any) -> None:
    async def main() -> None:
        async with AsyncClient(service.grpc_target, timeout=20) as c:
            res = await c.localize("tiny", scan(), roll_pitch_deg=(0.0, 20.0), gravity_sigma_deg=0.5)
            assert res.gravity_source == "request"
            assert np.allclose(service.priors[-1].down, down_from_roll_pitch(0.0, 20.0))
            assert service.priors[-1].sigma_deg == 0.5
            items = [it async for it in c.localize_stream("tiny", [scan()], gravity=(1.0, 0.0, 0.0))]
            assert items[0].result.gravity_source == "request"

    asyncio.run(main())


def test_cli_gravity_flags(service: Any, tmp_path: Any, capsys: Any) -> None:
    npy = tmp_path / "one.npy"
    np.save(npy, scan())
    target = ["--target", service.grpc_target, "--timeout", "20"]
    rc = cli_main([*target, "localize", "--map", "tiny", str(npy), "--gravity", "0,0,-1", "--json"])
    assert rc in (0, 3, 4) and json.loads(capsys.readouterr().out)["gravity_source"] == "request"
    rc = cli_main([*target, "localize", "--map", "tiny", str(npy), "--roll-pitch", "5,-3", "--json"])
    assert rc in (0, 3, 4) and np.allclose(service.priors[-1].down, down_from_roll_pitch(5, -3))
    capsys.readouterr()
    assert cli_main([*target, "localize", "--map", "tiny", str(npy), "--gravity", "0,0"]) == 1
    assert "--gravity" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: the two forms exclude each other
        both = ["--gravity", "0,0,-1", "--roll-pitch", "1,2"]
        cli_main([*target, "localize", "--map", "tiny", str(npy), *both])


# ---- the unary retry budget ---------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


class Unavailable(grpc.RpcError):
    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.UNAVAILABLE

    def details(self) -> str:
        return "connection refused"


def _outage(clock: FakeClock, until_s: float) -> Any:
    def call(request: Any, *, timeout: float, metadata: Any) -> str:
        clock.now += 0.002  # a refused connection answers in about that
        if clock.now < until_s:
            raise Unavailable()
        return "answered"

    return call


def test_default_retries_ride_out_a_replica_restart(monkeypatch: pytest.MonkeyPatch) -> None:
    import soar_client.client as client_module

    clock = FakeClock()
    monkeypatch.setattr(client_module, "time", clock)
    c = Client("127.0.0.1:1")
    try:
        # A replica restart: about 4.4 s until it answers again (and a slower one).
        for outage in (4.4, 7.0):
            clock.now = 0.0
            assert c._call(_outage(clock, outage), object(), None) == "answered"
        clock.now = 0.0
        with pytest.raises(UnavailableError):  # a lasting outage ends within the budget
            c._call(_outage(clock, 1e9), object(), None)
        assert RETRY_BUDGET_S <= clock.now <= RETRY_BUDGET_S + 0.1
    finally:
        c.close()


def test_retry_count_and_budget_both_bound() -> None:
    def after(tries: int, elapsed: float, retries: int | None) -> float | None:
        opts = ClientOptions(retries=retries, retry_budget_s=10.0, backoff=Backoff(base_s=0.1, cap_s=5.0))
        books = Retries(opts, started=0.0)
        books.attempt = tries
        return books.wait(elapsed)

    assert after(3, 0.5, retries=3) is None
    assert after(0, 10.0, retries=None) is None
    wait = after(8, 9.9, retries=None)
    assert wait is not None and 0.0 <= wait <= 0.1 + 1e-9
    with pytest.raises(ValueError):
        Client("127.0.0.1:1", retry_budget_s=-1)


def test_async_default_retries_ride_out_a_restart(monkeypatch: pytest.MonkeyPatch) -> None:
    import soar_client.aio as aio_module

    clock = FakeClock()

    async def fake_sleep(seconds: float) -> None:
        clock.sleep(seconds)

    monkeypatch.setattr(aio_module, "time", clock)
    monkeypatch.setattr(aio_module.asyncio, "sleep", fake_sleep)
    sync_call = _outage(clock, 4.4)

    async def call(request: Any, *, timeout: float, metadata: Any) -> str:
        return sync_call(request, timeout=timeout, metadata=metadata)

    async def main() -> None:
        c = AsyncClient("127.0.0.1:1")
        try:
            assert await c._call(call, object(), None) == "answered"
        finally:
            await c.close()

    asyncio.run(main())
