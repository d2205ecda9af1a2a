"""Calls through the router that say which replica served them.

The router names the replica in an `X-Soar-Replica` response header (gRPC: initial
metadata); the replicas' own /metrics counters confirm it independently for localize.
"""

from __future__ import annotations

import re

import grpc
import httpx
import numpy as np

from soar_client import codec
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc


def scan(n: int = 1500, seed: int = 0) -> np.ndarray:
    """Rolling ground below the sensor: enough points to pass the map's minimum."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-40.0, 40.0, size=(n, 2))
    z = -45.0 + 2.0 * np.sin(xy[:, :1] / 7.0)
    return np.hstack([xy, z]).astype(np.float32)


class Probe:
    def __init__(self, http_base: str, grpc_target: str) -> None:
        self.http = httpx.Client(base_url=http_base, timeout=30)
        self.channel = grpc.insecure_channel(grpc_target)
        self.stub = pb_grpc.LocalizationServiceStub(self.channel)
        self.payload = codec.encode(scan())

    def close(self) -> None:
        self.http.close()
        self.channel.close()

    # ---- cheap calls: map descriptions, no model loaded ---------------------------------------
    def rest_owner(self, map_id: str) -> str:
        r = self.http.get(f"/v1/maps/{map_id}")
        r.raise_for_status()
        return r.headers["x-soar-replica"]

    def grpc_owner(self, map_id: str) -> str:
        _, call = self.stub.GetMap.with_call(
            pb.GetMapRequest(map_id=map_id), metadata=(("x-soar-map-id", map_id),), timeout=10
        )
        return dict(call.initial_metadata())["x-soar-replica"]

    # ---- localize -------------------------------------------------------------------------------
    def rest_localize(self, map_id: str, headers: dict[str, str] | None = None) -> httpx.Response:
        return self.http.post(
            f"/v1/maps/{map_id}/localize",
            content=self.payload,
            headers={"content-type": "application/x-soar-scan", **(headers or {})},
        )

    def grpc_localize(
        self, map_id: str, request_id: str = "", timeout: float = 30.0
    ) -> tuple[pb.LocalizeResponse, grpc.Call]:
        req = pb.LocalizeRequest(map_id=map_id, request_id=request_id, scan=pb.Scan(payload=self.payload))
        return self.stub.Localize.with_call(req, metadata=(("x-soar-map-id", map_id),), timeout=timeout)


def request_count(metrics: str, map_id: str, transport: str, code: str | None = None) -> float:
    """Sum of soar_requests_total for one map and transport (and code) in a /metrics page."""
    total = 0.0
    for line in metrics.splitlines():
        m = re.match(r"soar_requests_total\{(.*)\} (\S+)$", line)
        if not m:
            continue
        labels = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
        wanted = labels.get("map_id") == map_id and labels.get("transport") == transport
        if wanted and (code is None or labels.get("code") == code):
            total += float(m.group(2))
    return total
