"""The gravity prior a drone sends with a scan: its IMU's "down" in the sensor frame.

Given as a down vector, or as roll and pitch (degrees) of a roll-pitch-yaw (Z-Y-X)
attitude: the body frame's view of world "down" (0, 0, -1) is R^T (0, 0, -1) =
(sin p, -sin r cos p, -cos r cos p); yaw does not change it. Computed here, in plain math,
because the client must not depend on the model package.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from soar_client.proto import localization_pb2 as pb

DEFAULT_SIGMA_DEG = 1.0


def down_from_roll_pitch(roll_deg: float, pitch_deg: float) -> tuple[float, float, float]:
    r, p = math.radians(roll_deg), math.radians(pitch_deg)
    return (math.sin(p), -math.sin(r) * math.cos(p), -math.cos(r) * math.cos(p))


def _finite(values: Sequence[float | str], n: int, what: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {n} numbers, got {values!r}") from None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be {n} finite numbers, got {values!r}")
    return out


def gravity_message(
    gravity: Sequence[float] | None = None,
    roll_pitch_deg: Sequence[float] | None = None,
    sigma_deg: float = DEFAULT_SIGMA_DEG,
) -> pb.Gravity | None:
    """The request's Gravity message, or None when neither form is given (the server then
    estimates gravity from the scan). ValueError for what the server would refuse."""
    if gravity is not None and roll_pitch_deg is not None:
        raise ValueError("give gravity or roll_pitch_deg, not both")
    if gravity is None and roll_pitch_deg is None:
        return None
    if roll_pitch_deg is not None:
        roll, pitch = _finite(roll_pitch_deg, 2, "roll_pitch_deg")
        down: tuple[float, ...] = down_from_roll_pitch(roll, pitch)
    else:
        assert gravity is not None  # returned above when both are None
        down = _finite(gravity, 3, "gravity")  # an array is no bool: never `gravity or ()`
        if math.sqrt(sum(v * v for v in down)) < 1e-6:
            raise ValueError("gravity must not be the zero vector: it is a direction (pointing down)")
    sigma = float(sigma_deg)
    if not (math.isfinite(sigma) and 0.0 <= sigma <= 90.0):
        raise ValueError(f"gravity_sigma_deg must be in [0, 90], got {sigma_deg!r}")
    return pb.Gravity(down_x=down[0], down_y=down[1], down_z=down[2], sigma_deg=sigma)


def parse_numbers(text: str, n: int, what: str) -> tuple[float, ...]:
    """`"x,y,z"` (CLI flags) -> n floats."""
    return _finite(text.split(","), n, what)
