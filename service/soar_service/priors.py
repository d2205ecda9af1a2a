"""The pose prior and the sweep motion of a request, read from any wire form into checked values.

gRPC carries `PosePrior` and `SweepMotion` messages. REST takes, beside a binary body,
`?pose_prior=x,y,z&pose_sigma_m=s[&pose_yaw_deg=a&pose_yaw_sigma_deg=b]` or
`X-Pose-Prior: x,y,z;sigma_m[;yaw_deg[;yaw_sigma_deg]]`, and `X-Sweep-Motion: wx,wy,wz;vx,vy,vz`
(rad/s; m/s); a JSON body has `"pose_prior": {"position": [x, y, z], "sigma_m": s,
"yaw_deg": a, "yaw_sigma_deg": b}` and `"motion": {"angular": [..], "velocity": [..]}`.
Every form ends in `parse_pose_prior` / `parse_motion`, so all refuse the same bad input
(wrong arity, NaN, infinity, a sigma that is not positive) with the same message.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from soar.pose.tracking import DEFAULT_YAW_SIGMA_DEG, PosePrior
from soar_service.errors import invalid
from soar_service.gravity import _number

# A map frame is local (metres from its origin); a prior farther than this is a unit mistake.
MAX_COORDINATE_M = 1e7


@dataclass(frozen=True)
class SweepMotion:
    """The sensor's motion during one sweep (sensor frame): angular rate rad/s, velocity m/s."""

    angular: tuple[float, float, float]
    velocity: tuple[float, float, float]


def parse_pose_prior(
    position: object, sigma_m: object, yaw_deg: object = None, yaw_sigma_deg: object = None
) -> PosePrior:
    if not isinstance(position, list | tuple) or len(position) != 3:
        raise invalid(f"pose_prior position must be three numbers x, y, z, got {position!r}")
    xyz = tuple(_number(v, "pose_prior coordinate") for v in position)
    if max(abs(v) for v in xyz) > MAX_COORDINATE_M:
        raise invalid(f"pose_prior position {xyz} is more than {MAX_COORDINATE_M:g} m from the map origin")
    if sigma_m is None:
        raise invalid("pose_prior needs sigma_m (its 1-sigma in metres, > 0)")
    sigma = _number(sigma_m, "pose_prior sigma_m")
    if not 0.0 < sigma <= MAX_COORDINATE_M:
        raise invalid(f"pose_prior sigma_m must be a positive number of metres, got {sigma:g}")
    yaw = None if yaw_deg is None else _number(yaw_deg, "pose_prior yaw_deg")
    if yaw_sigma_deg is not None and yaw is None:
        raise invalid("pose_prior yaw_sigma_deg needs yaw_deg beside it")
    ysig = (
        DEFAULT_YAW_SIGMA_DEG if yaw_sigma_deg is None else _number(yaw_sigma_deg, "pose_prior yaw_sigma_deg")
    )
    if not 0.0 < ysig <= 180.0:
        raise invalid(f"pose_prior yaw_sigma_deg must be in (0, 180] degrees, got {ysig:g}")
    return PosePrior(xyz, sigma, yaw, ysig)  # type: ignore[arg-type]


def parse_motion(angular: object, velocity: object) -> SweepMotion:
    out = []
    for name, vec in (("angular", angular), ("velocity", velocity)):
        if not isinstance(vec, list | tuple) or len(vec) != 3:
            raise invalid(f"motion {name} must be three numbers, got {vec!r}")
        out.append(tuple(_number(v, f"motion {name} component") for v in vec))
    return SweepMotion(out[0], out[1])  # type: ignore[arg-type]


# ---- gRPC ------------------------------------------------------------------------------------
def pose_prior_from_proto(request: Any) -> PosePrior | None:
    if not request.HasField("pose_prior"):
        return None
    p = request.pose_prior
    return parse_pose_prior(
        (p.x, p.y, p.z),
        p.sigma_m,
        p.yaw_deg if p.HasField("yaw_deg") else None,
        p.yaw_sigma_deg if p.HasField("yaw_sigma_deg") else None,
    )


def motion_from_proto(request: Any) -> SweepMotion | None:
    if not request.HasField("motion"):
        return None
    m = request.motion
    return parse_motion((m.angular_x, m.angular_y, m.angular_z), (m.velocity_x, m.velocity_y, m.velocity_z))


# ---- REST ------------------------------------------------------------------------------------
POSE_KEYS = {"position", "sigma_m", "yaw_deg", "yaw_sigma_deg"}


def pose_prior_from_json(doc: object) -> PosePrior | None:
    if doc is None:
        return None
    if not isinstance(doc, dict) or "position" not in doc:
        raise invalid('"pose_prior" must be an object {"position": [x, y, z], "sigma_m": 10.0}')
    extra = set(doc) - POSE_KEYS
    if extra:
        raise invalid(f'"pose_prior" has unknown fields {sorted(extra)}: expected {sorted(POSE_KEYS)}')
    return parse_pose_prior(doc["position"], doc.get("sigma_m"), doc.get("yaw_deg"), doc.get("yaw_sigma_deg"))


def motion_from_json(doc: object) -> SweepMotion | None:
    if doc is None:
        return None
    if not isinstance(doc, dict) or set(doc) != {"angular", "velocity"}:
        raise invalid('"motion" must be an object {"angular": [x, y, z], "velocity": [x, y, z]}')
    return parse_motion(doc["angular"], doc["velocity"])


def _float(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise invalid(f"{what} must be a number, got {text!r}") from None
    return _number(value, what)


def _floats(text: str, what: str) -> list[float]:
    return [_float(part, what) for part in text.split(",")]


def pose_prior_from_text(
    position: str | None, sigma: str | None, yaw: str | None = None, yaw_sigma: str | None = None
) -> PosePrior | None:
    """Query parameters pose_prior, pose_sigma_m, pose_yaw_deg, pose_yaw_sigma_deg."""
    if position is None:
        if any(v is not None for v in (sigma, yaw, yaw_sigma)):
            raise invalid("pose_sigma_m / pose_yaw_deg need pose_prior=x,y,z beside them")
        return None
    what = "pose_prior coordinate"
    return parse_pose_prior(
        _floats(position.strip(), what),
        None if sigma is None else _float(sigma, "pose_prior sigma_m"),
        None if yaw is None else _float(yaw, "pose_prior yaw_deg"),
        None if yaw_sigma is None else _float(yaw_sigma, "pose_prior yaw_sigma_deg"),
    )


def pose_prior_from_header(value: str | None) -> PosePrior | None:
    """`X-Pose-Prior: x,y,z;sigma_m[;yaw_deg[;yaw_sigma_deg]]`."""
    if value is None:
        return None
    parts = [p.strip() for p in value.split(";")]
    if len(parts) < 2 or len(parts) > 4:
        raise invalid("X-Pose-Prior must be x,y,z;sigma_m[;yaw_deg[;yaw_sigma_deg]]")
    parts += [None] * (4 - len(parts))  # type: ignore[list-item]
    return pose_prior_from_text(parts[0], parts[1], parts[2], parts[3])


def motion_from_header(value: str | None) -> SweepMotion | None:
    """`X-Sweep-Motion: wx,wy,wz;vx,vy,vz` (rad/s; m/s, sensor frame)."""
    if value is None:
        return None
    angular, sep, velocity = value.partition(";")
    if not sep:
        raise invalid("X-Sweep-Motion must be wx,wy,wz;vx,vy,vz")
    return parse_motion(
        _floats(angular.strip(), "motion angular component"),
        _floats(velocity.strip(), "motion velocity component"),
    )
