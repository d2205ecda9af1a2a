"""The pose prior of a request from any wire form, and ``Priors``: a request's three priors
(gravity, pose, motion) read together from each form.

gRPC carries a `PosePrior` message. REST takes, beside a binary body,
`?pose_prior=x,y,z&pose_sigma_m=s[&pose_yaw_deg=a&pose_yaw_sigma_deg=b]` or
`X-Pose-Prior: x,y,z;sigma_m[;yaw_deg[;yaw_sigma_deg]]`; a JSON body has `"pose_prior":
{"position": [x, y, z], "sigma_m": s, "yaw_deg": a, "yaw_sigma_deg": b}`. Every form ends in
`parse_pose_prior`, so all refuse the same bad input (wrong arity, NaN, infinity, a sigma that
is not positive) with the same message.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from soar.geometry.deskew import SweepMotion
from soar.geometry.gravity import GravityPrior
from soar.pose.tracking import DEFAULT_YAW_SIGMA_DEG, PosePrior
from soar_service.errors import invalid
from soar_service.wire import gravity as wire_gravity
from soar_service.wire import motion as wire_motion
from soar_service.wire import number, text_number, text_numbers

# A map frame is local (metres from its origin); a prior farther than this is a unit mistake.
MAX_COORDINATE_M = 1e7
POSE_KEYS = {"position", "sigma_m", "yaw_deg", "yaw_sigma_deg"}
# What each prior is called on the wire, for the message that refuses it given twice.
_WIRE_NAMES = {"gravity": "gravity", "pose": "pose_prior", "motion": "motion"}
T = TypeVar("T")


def parse_pose_prior(
    position: object, sigma_m: object, yaw_deg: object = None, yaw_sigma_deg: object = None
) -> PosePrior:
    if not isinstance(position, list | tuple) or len(position) != 3:
        raise invalid(f"pose_prior position must be three numbers x, y, z, got {position!r}")
    xyz = tuple(number(v, "pose_prior coordinate") for v in position)
    if max(abs(v) for v in xyz) > MAX_COORDINATE_M:
        raise invalid(f"pose_prior position {xyz} is more than {MAX_COORDINATE_M:g} m from the map origin")
    if sigma_m is None:
        raise invalid("pose_prior needs sigma_m (its 1-sigma in metres, > 0)")
    sigma = number(sigma_m, "pose_prior sigma_m")
    if not 0.0 < sigma <= MAX_COORDINATE_M:
        raise invalid(f"pose_prior sigma_m must be a positive number of metres, got {sigma:g}")
    yaw = None if yaw_deg is None else number(yaw_deg, "pose_prior yaw_deg")
    if yaw_sigma_deg is not None and yaw is None:
        raise invalid("pose_prior yaw_sigma_deg needs yaw_deg beside it")
    ysig = (
        DEFAULT_YAW_SIGMA_DEG if yaw_sigma_deg is None else number(yaw_sigma_deg, "pose_prior yaw_sigma_deg")
    )
    if not 0.0 < ysig <= 180.0:
        raise invalid(f"pose_prior yaw_sigma_deg must be in (0, 180] degrees, got {ysig:g}")
    return PosePrior(xyz, sigma, yaw, ysig)  # type: ignore[arg-type]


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


def pose_prior_from_json(doc: object) -> PosePrior | None:
    if doc is None:
        return None
    if not isinstance(doc, dict) or "position" not in doc:
        raise invalid('"pose_prior" must be an object {"position": [x, y, z], "sigma_m": 10.0}')
    extra = set(doc) - POSE_KEYS
    if extra:
        raise invalid(f'"pose_prior" has unknown fields {sorted(extra)}: expected {sorted(POSE_KEYS)}')
    return parse_pose_prior(doc["position"], doc.get("sigma_m"), doc.get("yaw_deg"), doc.get("yaw_sigma_deg"))


def pose_prior_from_text(
    position: str | None, sigma: str | None, yaw: str | None = None, yaw_sigma: str | None = None
) -> PosePrior | None:
    """Query parameters pose_prior, pose_sigma_m, pose_yaw_deg, pose_yaw_sigma_deg."""
    if position is None:
        if any(v is not None for v in (sigma, yaw, yaw_sigma)):
            raise invalid("pose_sigma_m / pose_yaw_deg need pose_prior=x,y,z beside them")
        return None
    return parse_pose_prior(
        text_numbers(position.strip(), "pose_prior coordinate"),
        None if sigma is None else text_number(sigma, "pose_prior sigma_m"),
        None if yaw is None else text_number(yaw, "pose_prior yaw_deg"),
        None if yaw_sigma is None else text_number(yaw_sigma, "pose_prior yaw_sigma_deg"),
    )


def pose_prior_from_header(value: str | None) -> PosePrior | None:
    """`X-Pose-Prior: x,y,z;sigma_m[;yaw_deg[;yaw_sigma_deg]]`."""
    if value is None:
        return None
    parts = [p.strip() for p in value.split(";")]
    if len(parts) < 2 or len(parts) > 4:
        raise invalid("X-Pose-Prior must be x,y,z;sigma_m[;yaw_deg[;yaw_sigma_deg]]")
    return pose_prior_from_text(*parts)


def _one_of(what: str, header: str, from_query: T | None, from_header: T | None) -> T | None:
    if from_query is not None and from_header is not None:
        raise invalid(f"{what} is given twice: as the {what} query parameter and as {header}")
    return from_query if from_query is not None else from_header


@dataclass(frozen=True)
class Priors:
    """What a request says besides its points: gravity, a pose prior, the sweep's motion.
    Each form is read in the order below (REST's query and headers: pose, motion, gravity),
    so the first bad prior is the one refused."""

    gravity: GravityPrior | None = None
    pose: PosePrior | None = None
    motion: SweepMotion | None = None

    @classmethod
    def from_proto(cls, request: Any) -> Priors:
        """A gRPC request's priors (``LocalizeRequest`` or ``LocalizeStreamRequest``)."""
        gravity = wire_gravity.from_proto(request)
        pose = pose_prior_from_proto(request)
        return cls(gravity, pose, wire_motion.from_proto(request))

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> Priors:
        """A JSON body's `"gravity"`, `"pose_prior"` and `"motion"` members."""
        gravity = wire_gravity.from_json(doc.get("gravity"))
        pose = pose_prior_from_json(doc.get("pose_prior"))
        return cls(gravity, pose, wire_motion.from_json(doc.get("motion")))

    @classmethod
    def beside_body(cls, q: Mapping[str, str], h: Mapping[str, str]) -> Priors:
        """A REST request's query parameters ``q`` and headers ``h`` (names in lower case); a
        prior given as both is refused."""
        pose = _one_of(
            "pose_prior",
            "X-Pose-Prior",
            pose_prior_from_text(
                q.get("pose_prior"), q.get("pose_sigma_m"), q.get("pose_yaw_deg"), q.get("pose_yaw_sigma_deg")
            ),
            pose_prior_from_header(h.get("x-pose-prior")),
        )
        motion = wire_motion.from_header(h.get("x-sweep-motion"))
        gravity = _one_of(
            "gravity",
            "X-Gravity",
            wire_gravity.from_text(q.get("gravity"), q.get("gravity_sigma_deg")),
            wire_gravity.from_header(h.get("x-gravity")),
        )
        return cls(gravity, pose, motion)

    def merged(self, outside: Priors) -> Priors:
        """The body's priors with those beside it (query, headers); each may come once only."""
        for name, what in _WIRE_NAMES.items():
            if getattr(self, name) is not None and getattr(outside, name) is not None:
                raise invalid(f"{what} is given twice: in the JSON body and as a query parameter or header")
        return Priors(
            self.gravity or outside.gravity, self.pose or outside.pose, self.motion or outside.motion
        )
