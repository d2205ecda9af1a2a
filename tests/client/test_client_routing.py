"""The client names the map in its call metadata, so a load balancer can route gRPC by map id."""

from __future__ import annotations

from concurrent import futures

import grpc

from soar_client import Client
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc


class _Recorder(pb_grpc.LocalizationServiceServicer):
    def __init__(self) -> None:
        self.seen: list[dict[str, str]] = []

    def GetMap(self, request, context):
        self.seen.append(dict(context.invocation_metadata()))
        return pb.GetMapResponse(map=pb.MapInfo(map_id=request.map_id, voxel_size_m=0.3, max_range_m=100))

    def ListMaps(self, request, context):
        self.seen.append(dict(context.invocation_metadata()))
        return pb.ListMapsResponse()


def test_map_id_travels_as_metadata() -> None:
    recorder = _Recorder()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    pb_grpc.add_LocalizationServiceServicer_to_server(recorder, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with Client(f"127.0.0.1:{port}", timeout=5.0, token="t0k") as client:
            client.get_map("town-2")
            client.list_maps()
    finally:
        server.stop(None)
    by_map, listing = recorder.seen
    assert by_map["x-soar-map-id"] == "town-2"
    assert by_map["authorization"] == "Bearer t0k"
    assert "x-soar-map-id" not in listing  # no map, no routing key
