"""The sweep's motion of a request, read from any wire form into the model's ``SweepMotion``
(the type the map's deskew takes, so the service has no second one to keep in step).

gRPC carries a `SweepMotion` message; REST takes `"motion": {"angular": [..], "velocity": [..]}`
in a JSON body, or `X-Sweep-Motion: wx,wy,wz;vx,vy,vz` beside a binary one (rad/s; m/s, the
sensor frame). Every form ends in `parse_motion`, so all refuse the same bad input.
"""

from __future__ import annotations

from typing import Any

from soar.geometry.deskew import SweepMotion
from soar_service.errors import invalid
from soar_service.wire import number, text_numbers


def parse_motion(angular: object, velocity: object) -> SweepMotion:
    out = []
    for name, vec in (("angular", angular), ("velocity", velocity)):
        if not isinstance(vec, list | tuple) or len(vec) != 3:
            raise invalid(f"motion {name} must be three numbers, got {vec!r}")
        out.append(tuple(number(v, f"motion {name} component") for v in vec))
    try:
        return SweepMotion(out[0], out[1])  # type: ignore[arg-type]
    except ValueError as exc:  # the model's own bound: faster than any drone's IMU reports
        raise invalid(str(exc)) from None


def from_proto(request: Any) -> SweepMotion | None:
    """LocalizeRequest / LocalizeStreamRequest -> motion, or None when the field is unset."""
    if not request.HasField("motion"):
        return None
    m = request.motion
    return parse_motion((m.angular_x, m.angular_y, m.angular_z), (m.velocity_x, m.velocity_y, m.velocity_z))


def from_json(doc: object) -> SweepMotion | None:
    """The `"motion"` member of a JSON body, or None when absent."""
    if doc is None:
        return None
    if not isinstance(doc, dict) or set(doc) != {"angular", "velocity"}:
        raise invalid('"motion" must be an object {"angular": [x, y, z], "velocity": [x, y, z]}')
    return parse_motion(doc["angular"], doc["velocity"])


def from_header(value: str | None) -> SweepMotion | None:
    """`X-Sweep-Motion: wx,wy,wz;vx,vy,vz` (rad/s; m/s, sensor frame)."""
    if value is None:
        return None
    angular, sep, velocity = value.partition(";")
    if not sep:
        raise invalid("X-Sweep-Motion must be wx,wy,wz;vx,vy,vz")
    return parse_motion(
        text_numbers(angular.strip(), "motion angular component"),
        text_numbers(velocity.strip(), "motion velocity component"),
    )
