"""Velodyne pcaps through velodyne-decoder (``pip install 'soar-client[velodyne]'``, imported
only when one is opened): every model it knows (VLP-16/32, HDL-32/64, Alpha Prime), the model
found from the packets, each rotation a frame of points (sensor frame, metres) with per-point
times within its sweep. A pcap is Velodyne's when its first UDP packets carry the 1,206-byte
data payload; Ouster pcaps (``soar_client.ouster``) never do.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from soar_client.codec_bits import DecodedScan
from soar_client.udp_pcap import PcapRecording, RecordingError, sniff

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
        try:
            import velodyne_decoder  # noqa: F401
        except ImportError as exc:
            raise RecordingError(
                "reading Velodyne pcaps needs velodyne-decoder: pip install 'soar-client[velodyne]'"
            ) from exc

    def frames(self) -> Iterator[tuple[float, DecodedScan]]:
        """(the rotation's host time, its points and times) for each whole rotation."""
        import velodyne_decoder as vd

        try:
            for stamp, cloud in vd.read_pcap(str(self.path)):
                t = cloud[:, 4]  # seconds, relative to the rotation's stamp
                times = (t - t.min()).astype(np.float32) if len(t) else None
                yield float(stamp.host), DecodedScan(np.ascontiguousarray(cloud[:, :3], np.float32), times)
        except (RuntimeError, ValueError) as exc:  # the decoder's own errors
            raise RecordingError(f"{self.path}: cannot decode its packets ({exc})") from None
