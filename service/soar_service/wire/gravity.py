"""The gravity prior of a request, read from any of its wire forms into one checked value.

gRPC carries a `Gravity` message; REST takes `"gravity": {"down": [x, y, z], "sigma_deg": s}`
in a JSON body, or `?gravity=x,y,z&gravity_sigma_deg=s` / `X-Gravity: x,y,z[;s]` beside a
binary one. Every form ends in `parse_gravity`, so all of them refuse the same bad input
(wrong arity, NaN, a zero vector, a sigma outside [0, 90]) with the same message.
"""

from __future__ import annotations

import math
from typing import Any

from soar.geometry.gravity import GravityPrior
from soar_service.errors import invalid
from soar_service.wire import number, text_number

DEFAULT_SIGMA_DEG = 1.0


def parse_gravity(down: object, sigma_deg: object = None) -> GravityPrior:
    """A checked prior from a down vector (three numbers) and an optional 1-sigma (degrees)."""
    if not isinstance(down, list | tuple) or len(down) != 3:
        raise invalid(f"gravity must be three numbers x, y, z (a down vector), got {down!r}")
    vec = tuple(number(v, "gravity component") for v in down)
    if math.hypot(*vec) < 1e-6:  # hypot, not sqrt(sum of squares): 1e308 squared overflows
        raise invalid("gravity must not be the zero vector: it is a direction (pointing down)")
    # Only the direction matters: scale by the largest component first, so that a vector of
    # huge components (1e308, 1e308, 1e308) normalises to what it points at instead of 0/inf.
    scale = max(abs(v) for v in vec)
    vec = tuple(v / scale for v in vec)
    sigma = DEFAULT_SIGMA_DEG if sigma_deg is None else number(sigma_deg, "gravity sigma_deg")
    if not 0.0 <= sigma <= 90.0:
        raise invalid(f"gravity sigma_deg must be in [0, 90] degrees, got {sigma:g}")
    return GravityPrior(down=vec, sigma_deg=sigma)  # type: ignore[arg-type]


def from_proto(request: Any) -> GravityPrior | None:
    """LocalizeRequest / LocalizeStreamRequest -> prior, or None when the field is unset."""
    if not request.HasField("gravity"):
        return None
    g = request.gravity
    sigma = g.sigma_deg if g.HasField("sigma_deg") else None
    return parse_gravity((g.down_x, g.down_y, g.down_z), sigma)


def from_json(doc: object) -> GravityPrior | None:
    """The `"gravity"` member of a JSON body: {"down": [x, y, z], "sigma_deg": s} or absent."""
    if doc is None:
        return None
    if not isinstance(doc, dict) or "down" not in doc:
        raise invalid('"gravity" must be an object {"down": [x, y, z], "sigma_deg": 1.0}')
    extra = set(doc) - {"down", "sigma_deg"}
    if extra:
        raise invalid(f'"gravity" has unknown fields {sorted(extra)}: expected "down" and "sigma_deg"')
    return parse_gravity(doc["down"], doc.get("sigma_deg"))


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(part) for part in text.split(",")]
    except ValueError:
        raise invalid(f"{what} must be comma-separated numbers x,y,z, got {text!r}") from None


def from_text(down: str | None, sigma: str | None, *, what: str = "gravity") -> GravityPrior | None:
    """Query parameters `gravity=x,y,z` and `gravity_sigma_deg=s` (None: not given)."""
    if down is None:
        if sigma is not None:
            raise invalid("gravity_sigma_deg needs gravity=x,y,z beside it")
        return None
    sig = None if sigma is None else text_number(sigma, "gravity sigma_deg")
    return parse_gravity(_floats(down.strip(), what), sig)


def from_header(value: str | None) -> GravityPrior | None:
    """`X-Gravity: x,y,z` or `X-Gravity: x,y,z;sigma_deg`."""
    if value is None:
        return None
    down, _, sigma = value.partition(";")
    return from_text(down, sigma.strip() or None, what="X-Gravity")
