"""Smoke test of map-id routing: three replicas and the router on loopback.

Checks, in order (bounded: about 150 requests in all):
  1. 30 map ids: each lands on one replica over REST and gRPC alike.
  2. Localize on two ids per replica: the replicas' own /metrics agree with the router.
  3. The router passes the client's request id and deadline on (REST header, gRPC timeout).
  4. A replica that answers 503 for a map (its copy is corrupt) is skipped: the client gets 200;
     so is one that answers 429 (busy) to a burst of scans for one map.
  5. A killed replica: requests for its ids are served at once by another replica; once
     the router marks it down, its ids have moved and no other id has.
"""

from __future__ import annotations

import argparse
import collections
import signal
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import httpx
from fleet import Fleet
from probe import Probe, request_count

MAP_IDS = [f"m{i:02d}" for i in range(30)]
# Valid on r1 and r3, corrupt on r2 (503 there): the ones r2 owns must be served elsewhere.
BROKEN_ON_R2 = [f"b{i}" for i in range(6)]


def check(ok: bool, what: str) -> None:
    print(("ok   " if ok else "FAIL ") + what, flush=True)
    if not ok:
        raise AssertionError(what)


def owners(probe: Probe, ids: list[str]) -> tuple[dict[str, str], dict[str, str]]:
    return {m: probe.rest_owner(m) for m in ids}, {m: probe.grpc_owner(m) for m in ids}


def check_router_health(fleet: Fleet) -> None:
    code = httpx.get(fleet.router.health, timeout=5).status_code
    check(code == 200, f"router /healthz {code} with replicas in the ring")


def check_routing(probe: Probe) -> dict[str, str]:
    rest, grpc_ = owners(probe, MAP_IDS)
    same = sum(rest[m] == grpc_[m] for m in MAP_IDS)
    spread = dict(sorted(collections.Counter(rest.values()).items()))
    check(same == len(MAP_IDS), f"same replica over REST and gRPC for {same}/{len(MAP_IDS)} map ids {spread}")
    return rest


def check_metrics_agree(fleet: Fleet, probe: Probe, owner: dict[str, str]) -> None:
    sample = []
    for r in fleet.replicas:
        sample += [m for m in MAP_IDS if owner[m] == r.name][:2]
    for m in sample:
        check(probe.rest_localize(m).status_code == 200, f"REST localize {m} through the router")
        probe.grpc_localize(m)
    pages = {r.name: r.metrics() for r in fleet.replicas}
    for m in sample:
        for transport in ("rest", "grpc"):
            served = [n for n, page in pages.items() if request_count(page, m, transport) > 0]
            said = owner[m]
            check(served == [said], f"{m} {transport}: served by {served} per /metrics, router said {said}")


def check_request_id_and_deadline(fleet: Fleet, probe: Probe, owner: dict[str, str]) -> None:
    m = MAP_IDS[0]
    r = probe.rest_localize(m, {"X-Request-Id": "smoke-rest-1"})
    echoed = r.headers.get("x-request-id")
    check(echoed == "smoke-rest-1", "REST: the client's X-Request-Id reaches the replica")
    r = probe.rest_localize(m)
    made = r.headers.get("x-request-id", "")
    check(len(made) == 36, f"REST: the router makes a request id when the client sends none ({made})")
    _, call = probe.grpc_localize(m, request_id="smoke-grpc-1")
    trailing = dict(call.trailing_metadata())
    check(trailing.get("x-request-id") == "smoke-grpc-1", "gRPC: the request id reaches the replica")

    # A deadline far shorter than one localization (about 35 ms on an idle machine, more in CI)
    # but longer than the loopback hops: the replica's own answer proves it got it.
    r = probe.rest_localize(m, {"X-Request-Timeout-Ms": "1"})
    code = r.json().get("error", {}).get("code") if r.status_code == 504 else r.status_code
    check(code == "DEADLINE_EXCEEDED", f"REST: X-Request-Timeout-Ms reaches the replica (got {code})")
    target = fleet.replica(owner[m])
    before = request_count(target.metrics(), m, "grpc", "DEADLINE_EXCEEDED")
    try:
        probe.grpc_localize(m, timeout=0.01)
    except grpc.RpcError as err:
        assert err.code() == grpc.StatusCode.DEADLINE_EXCEEDED, err
    after = before
    for _ in range(20):  # the replica records the call when its own deadline fires
        after = request_count(target.metrics(), m, "grpc", "DEADLINE_EXCEEDED")
        if after > before:
            break
        time.sleep(0.1)
    check(after > before, "gRPC: the client's deadline (grpc-timeout) reaches the replica")


def check_broken_replica_skipped(fleet: Fleet, probe: Probe) -> None:
    answered = {m: probe.rest_localize(m) for m in BROKEN_ON_R2}
    page = fleet.replica("r2").metrics()
    refused = [m for m in BROKEN_ON_R2 if request_count(page, m, "rest", "UNAVAILABLE") > 0]
    check(len(refused) > 0, f"r2 answered 503 for {refused} (owned by r2)")
    for m in refused:
        r = answered[m]
        got = (r.status_code, r.headers.get("x-soar-replica"))
        check(r.status_code == 200 and got[1] != "r2", f"{m}: 503 on r2 skipped, served by {got}")


def check_busy_replica_skipped(fleet: Fleet, probe: Probe, owner: dict[str, str]) -> None:
    # 8 scans at once for one map; its replica takes 1 + 4 queued and refuses the rest (429).
    m = MAP_IDS[1]
    target = fleet.replica(owner[m])
    before = request_count(target.metrics(), m, "rest", "RESOURCE_EXHAUSTED")
    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(lambda _: probe.rest_localize(m), range(8)))
    refused = request_count(target.metrics(), m, "rest", "RESOURCE_EXHAUSTED") - before
    elsewhere = [
        r.headers.get("x-soar-replica") for r in answers if r.headers.get("x-soar-replica") != target.name
    ]
    codes = collections.Counter(r.status_code for r in answers)
    check(refused > 0, f"{target.name} answered 429 to {refused:.0f} of 8 concurrent scans for {m}")
    check(
        codes == {200: 8} and len(elsewhere) == refused, f"429 skipped: {codes}, served elsewhere {elsewhere}"
    )


def check_kill(fleet: Fleet, probe: Probe, owner: dict[str, str]) -> None:
    victim = collections.Counter(owner.values()).most_common(1)[0][0]
    mine = [m for m in MAP_IDS if owner[m] == victim]
    fleet.replica(victim).kill()
    killed_at = time.monotonic()
    m = mine[0]
    rest_now, grpc_now = probe.rest_owner(m), probe.grpc_owner(m)
    now = f"{rest_now} / {grpc_now}"
    check(victim not in (rest_now, grpc_now), f"{victim} killed: {m} served at once by {now}")
    fleet.router.wait_states({victim: "DOWN"})
    print(f"     the router marked {victim} down {time.monotonic() - killed_at:.1f} s after the kill")
    rest, grpc_ = owners(probe, MAP_IDS)
    moved = [m for m in MAP_IDS if rest[m] != owner[m]]
    what = f"{victim} down: its {len(mine)} ids moved, {len(moved)} moved in all"
    check(sorted(moved) == sorted(mine), what)
    check(all(rest[m] == grpc_[m] for m in MAP_IDS), "after the kill REST and gRPC still agree on every id")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--keep", action="store_true", help="keep the work directory")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="soar-smoke-"))
    fleet = Fleet(work, MAP_IDS + BROKEN_ON_R2, broken={"r2": BROKEN_ON_R2})
    # SIGTERM (a CI timeout) must still stop the replicas and the router.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    t0 = time.monotonic()
    probe = None
    try:
        fleet.start()
        probe = Probe(fleet.router.http, fleet.router.grpc)
        check_router_health(fleet)
        owner = check_routing(probe)
        check_metrics_agree(fleet, probe, owner)
        check_request_id_and_deadline(fleet, probe, owner)
        check_broken_replica_skipped(fleet, probe)
        check_busy_replica_skipped(fleet, probe, owner)
        check_kill(fleet, probe, owner)
    except BaseException:
        fleet.dump_logs()
        raise
    finally:
        if probe is not None:
            probe.close()
        fleet.stop()
        if not args.keep:
            fleet.remove()
    print(f"smoke: passed in {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
