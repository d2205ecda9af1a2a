"""The pose prior and sweep motion a client may send with a scan, as wire messages.

A pose prior is a rough sensor position in the map frame (a coarse GNSS fix, a ground
station's estimate) with its 1-sigma in metres, optionally a heading (degrees,
counter-clockwise about the map's vertical from its x axis) with its 1-sigma. The server
then tracks: it searches near the prior and falls back to the whole map when that fails
(the result's ``mode`` says which). The checks are the server's, so bad input fails here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from soar_client.gravity import _finite  # one check of a numeric vector for both priors
from soar_client.proto import localization_pb2 as pb


def pose_prior_message(
    position: Sequence[float] | None,
    sigma_m: float | None = None,
    yaw_deg: float | None = None,
    yaw_sigma_deg: float | None = None,
) -> pb.PosePrior | None:
    """The request's PosePrior, or None without a position. ValueError for what the server refuses."""
    if position is None:
        if sigma_m is not None or yaw_deg is not None:
            raise ValueError("a pose prior's sigma or yaw needs its position")
        return None
    x, y, z = _finite(position, 3, "pose prior position")
    if sigma_m is None:
        raise ValueError("a pose prior needs sigma_m (its 1-sigma in metres, > 0)")
    sigma = float(sigma_m)
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"pose prior sigma_m must be a positive number of metres, got {sigma_m!r}")
    msg = pb.PosePrior(x=x, y=y, z=z, sigma_m=sigma)
    if yaw_deg is not None:
        (yaw,) = _finite([yaw_deg], 1, "pose prior yaw_deg")
        msg.yaw_deg = yaw
        if yaw_sigma_deg is not None:
            (ys,) = _finite([yaw_sigma_deg], 1, "pose prior yaw_sigma_deg")
            if not 0 < ys <= 180:
                raise ValueError(f"pose prior yaw_sigma_deg must be in (0, 180], got {yaw_sigma_deg!r}")
            msg.yaw_sigma_deg = ys
    elif yaw_sigma_deg is not None:
        raise ValueError("a pose prior's yaw_sigma_deg needs its yaw_deg")
    return msg


def motion_message(
    angular: Sequence[float] | None, velocity: Sequence[float] | None
) -> pb.SweepMotion | None:
    """The request's SweepMotion (rad/s and m/s, sensor frame), or None when neither is given."""
    if angular is None and velocity is None:
        return None
    wx, wy, wz = _finite(angular if angular is not None else (0.0, 0.0, 0.0), 3, "motion angular")
    vx, vy, vz = _finite(velocity if velocity is not None else (0.0, 0.0, 0.0), 3, "motion velocity")
    return pb.SweepMotion(
        angular_x=wx, angular_y=wy, angular_z=wz, velocity_x=vx, velocity_y=vy, velocity_z=vz
    )
