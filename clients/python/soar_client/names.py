"""Map ids and versions: one rule for the client, the map packages and the service.

Both are directory names in the map store and routing keys on the wire, so they must be
safe as path components: 1 to 64 characters, a letter or digit first, then letters,
digits, ``.``, ``_`` or ``-``, and never ``..``. Map ids are lower case (they route
requests and name Kubernetes objects); versions may use upper case (a new version is a
UTC time stamp such as ``20250101T120000123456Z``). A name starting with ``.`` is an
in-progress directory and is never listed.

Pure Python (``re`` only): ``soar.mappkg`` and ``soar_service.registry`` import it
without pulling in the gRPC client.
"""

from __future__ import annotations

import re
from typing import TypeGuard

MAP_ID_RE = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")
VERSION_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
MAP_ID_RULE = "[a-z0-9][a-z0-9._-]{0,63}, no '..'"
VERSION_RULE = "[A-Za-z0-9][A-Za-z0-9._-]{0,63}, no '..'"


def is_map_id(name: object) -> TypeGuard[str]:
    return isinstance(name, str) and MAP_ID_RE.fullmatch(name) is not None and ".." not in name


def is_version(name: object) -> TypeGuard[str]:
    return isinstance(name, str) and VERSION_RE.fullmatch(name) is not None and ".." not in name


def check_map_id(map_id: object) -> str:
    """``map_id`` if it is a valid map id, else ValueError naming the rule."""
    if not is_map_id(map_id):
        raise ValueError(f"invalid map id {map_id!r}: expected {MAP_ID_RULE}")
    return map_id


def check_version(version: object) -> str:
    """``version`` if it is a valid map version, else ValueError naming the rule."""
    if not is_version(version):
        raise ValueError(f"invalid map version {version!r}: expected {VERSION_RULE}")
    return version


__all__ = [
    "MAP_ID_RE",
    "MAP_ID_RULE",
    "VERSION_RE",
    "VERSION_RULE",
    "check_map_id",
    "check_version",
    "is_map_id",
    "is_version",
]
