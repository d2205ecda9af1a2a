"""What the router adds to a request: median and p90 of one small REST call (a map's
description) and one gRPC GetMap, straight to a replica and through the router.

    python deploy/smoke/latency.py [--n 200]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import grpc
import httpx
from fleet import Fleet

from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc


def timed(fn, n: int) -> tuple[float, float]:
    fn()  # connection set-up is not what is measured
    ms = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ms.append(1000 * (time.perf_counter() - t))
    return statistics.median(ms), statistics.quantiles(ms, n=10)[-1]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=200)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="soar-latency-"))
    fleet = Fleet(work, ["m00"], broken={}, n=1)
    try:
        fleet.start()
        r = fleet.replicas[0]
        for name, http, target in [
            ("direct", f"http://{r.http}", r.grpc),
            ("router", fleet.router.http, fleet.router.grpc),
        ]:
            with httpx.Client(base_url=http) as c, grpc.insecure_channel(target) as ch:
                stub = pb_grpc.LocalizationServiceStub(ch)
                req, md = pb.GetMapRequest(map_id="m00"), (("x-soar-map-id", "m00"),)
                rest = timed(lambda c=c: c.get("/v1/maps/m00").raise_for_status(), args.n)
                rpc = timed(
                    lambda stub=stub, req=req, md=md: stub.GetMap(req, metadata=md, timeout=5), args.n
                )
            print(f"{name}: REST median {rest[0]:.2f} ms p90 {rest[1]:.2f} ms;", end=" ")
            print(f"gRPC median {rpc[0]:.2f} ms p90 {rpc[1]:.2f} ms")
    finally:
        fleet.stop()
        fleet.remove()


if __name__ == "__main__":
    main()
