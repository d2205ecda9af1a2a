"""A small spinning sensor for the sensor-range tests of the client and the service."""

from __future__ import annotations

import numpy as np

from soar_client.sensor_image import SensorIntrinsics


def spinner(seed: float) -> tuple[SensorIntrinsics, np.ndarray]:
    """A 16-beam spinner of its own id (``seed`` turns its encoder) and a (16, 360) range image of
    it: the lower half of the beams returns at 30 m, the upper half nothing."""
    intr = SensorIntrinsics.from_beam_table(np.linspace(-30, 10, 16), np.zeros(16), 360, encoder0_deg=seed)
    ranges = np.zeros((16, 360))
    ranges[:8] = 30.0
    return intr, ranges
