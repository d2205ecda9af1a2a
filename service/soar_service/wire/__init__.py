"""What a localization request says besides its scan, read from each wire form into checked values.

``gravity``: the gravity prior; ``priors``: the pose prior, and ``Priors`` (a request's three,
from a gRPC message, a JSON body, or the query and headers beside a binary body); ``motion``:
the sweep's motion as the model's ``SweepMotion``. Every form of a value ends in its one
``parse_*``, so all refuse the same bad input with the same message; every number in them is
checked by ``number`` below.
"""

from __future__ import annotations

import math

from soar_service.errors import invalid


def number(value: object, what: str) -> float:
    """A finite float, else INVALID_ARGUMENT naming ``what``."""
    # bool is an int to Python; `true` as a coordinate is a client bug, not 1.0.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise invalid(f"{what} must be a number, got {value!r}")
    try:
        out = float(value)
    except OverflowError:  # a 400-digit integer
        raise invalid(f"{what} is out of range") from None
    if not math.isfinite(out):
        raise invalid(f"{what} must be finite, got {out}")
    return out


def text_number(text: str, what: str) -> float:
    """``number`` of a query parameter's or a header's text."""
    try:
        value = float(text)
    except ValueError:
        raise invalid(f"{what} must be a number, got {text!r}") from None
    return number(value, what)


def text_numbers(text: str, what: str) -> list[float]:
    """Comma-separated ``text_number``s: x,y,z."""
    return [text_number(part, what) for part in text.split(",")]
