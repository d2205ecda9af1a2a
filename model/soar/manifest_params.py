"""Frozen parameter dataclasses that travel in map manifests (numpy-free, torch-free).

Every settings class a manifest stores (geometry, descriptors, solvers, refinement, the
network's sizes) round-trips through ``to_dict`` / ``from_dict``: JSON lists come back as
tuples, and an unknown key is a clear error rather than a silently ignored setting.
"""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import Any, ClassVar, TypeVar

T = TypeVar("T", bound="ManifestParams")


class ManifestParams:
    """Mixin for a frozen dataclass: ``to_dict`` for the manifest, ``from_dict`` back."""

    # What the class is called in the error for an unknown key ("RANSAC parameters", ...).
    KIND: ClassVar[str] = "parameters"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls: type[T], data: dict[str, Any]) -> T:
        known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown {cls.KIND}: {sorted(unknown)}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()})
