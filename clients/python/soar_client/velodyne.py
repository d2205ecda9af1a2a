"""Velodyne pcaps and packet bags through velodyne-decoder (``pip install 'soar-client[velodyne]'``,
imported only when one is opened): every model it knows (VLP-16/32, HDL-32/64, Alpha Prime), the
model found from the packets, each rotation (a bag: each ``velodyne_msgs/VelodyneScan``) a frame of
points (sensor frame, metres) with per-point times within its sweep. A pcap is Velodyne's when its
first UDP packets carry the 1,206-byte data payload (read by ``udp_pcap``: pcapng, cooked, VLAN);
Ouster pcaps (``soar_client.ouster``) never do.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import suppress
from pathlib import Path
from typing import Any

import numpy as np

from soar_client.codec_bits import DecodedScan
from soar_client.udp_pcap import PcapRecording, RecordingError, payloads, sniff

__all__ = ["RecordingError", "VelodyneRecording", "is_velodyne_pcap"]

DATA_PAYLOAD = 1206  # bytes of a Velodyne data packet's UDP payload


def is_velodyne_pcap(path: str | Path) -> bool:
    """Whether ``path`` is a classic pcap whose first packets are Velodyne data (Ethernet/IPv4/UDP)."""
    return sniff(path, lambda p: len(p) == DATA_PAYLOAD)


class VelodyneRecording(PcapRecording):
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not is_velodyne_pcap(self.path):
            raise RecordingError(f"{self.path}: not a Velodyne pcap (no {DATA_PAYLOAD}-byte data packets)")
        _decoder()

    def frames(self) -> Iterator[tuple[float, DecodedScan]]:
        """(the rotation's host time, its points and times) for each rotation."""
        vd, model = _decoder(), (None, None)
        with suppress(ValueError):  # an HDL-64E's model and calibration, from its status bytes
            model = vd.hdl64e.detect_hdl64e(str(self.path))
        decoder = vd.StreamDecoder(vd.Config(model=model[0], calibration=model[1]))
        try:
            for host, data in payloads(self.path):
                if len(data) == DATA_PAYLOAD and (rotation := decoder.decode(host, data)) is not None:
                    yield _scan(*rotation)
            if (rotation := decoder.finish()) is not None:
                yield _scan(*rotation)
        except RecordingError:
            raise
        except (RuntimeError, ValueError) as exc:  # the decoder's own errors
            raise RecordingError(f"{self.path}: cannot decode its packets ({exc})") from None


def decode_scan(packets: list[tuple[float, bytes]]) -> DecodedScan:
    """A ``velodyne_msgs/VelodyneScan``'s packets (stamp s, 1,206 bytes) as one scan."""
    vd = _decoder()
    vector = vd.PacketVector([vd.VelodynePacket(stamp, data) for stamp, data in packets])
    return _scan(*vd.ScanDecoder(vd.Config()).decode(vector))[1]


def _decoder() -> Any:
    try:
        return __import__("velodyne_decoder")
    except ImportError as exc:
        raise RecordingError(
            "reading Velodyne packets needs velodyne-decoder: pip install 'soar-client[velodyne]'"
        ) from exc


def _scan(stamp: Any, cloud: np.ndarray) -> tuple[float, DecodedScan]:
    t = cloud[:, 4]  # seconds, relative to the rotation's stamp
    times = (t - t.min()).astype(np.float32) if len(t) else None
    return float(stamp.host), DecodedScan(np.ascontiguousarray(cloud[:, :3], np.float32), times)
