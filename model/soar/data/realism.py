"""The realism axes of the benchmark, applied to the test flights (docs/realism.md).

The mapping flights (01, 02) stay those of the plain benchmark, so a map built once serves
every axis; the test flights (03, 04) are flown again with one or more of:

- ``imu``: attitude error of the reported gravity (soar.data.imu.ImuError);
- ``motion``: motion during the sweep, with per-point time stored (soar.data.sweep);
- ``changes``: the world changed after mapping (soar.data.changes), drawn from ``change_seed``;
- ``test_sensor``: another sensor for the test flights (maps from one sensor, queries from another);
- ``altitude``: the test flights' altitude band (the plain benchmark flies 40-85 m);
- ``outside``: the test flights shifted by this fraction of the extent (in a seeded direction),
  so that part of each leaves the area the mapping flights covered.

``RealismConfig()`` applies nothing: the plain benchmark, byte for byte. Named presets
(``PRESETS``) are what ``soar data synth --realism NAME`` and bench/realism.py use.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from soar.data.changes import LEVELS as CHANGE_LEVELS
from soar.data.imu import ImuError
from soar.data.sweep import MOTION_LEVELS

PLAIN_ALTITUDE = (40.0, 85.0)


@dataclass(frozen=True)
class RealismConfig:
    imu: ImuError | None = None
    motion: str = "none"
    changes: str = "none"
    change_seed: int = 1
    test_sensor: str | None = None
    altitude: tuple[float, float] | None = None
    outside: float = 0.0
    applies_to: tuple[str, ...] = field(default=("03", "04"))

    def __post_init__(self) -> None:
        if self.motion not in MOTION_LEVELS:
            raise ValueError(
                f"unknown motion level {self.motion!r}; expected one of {', '.join(MOTION_LEVELS)}"
            )
        if self.changes not in CHANGE_LEVELS:
            raise ValueError(
                f"unknown change level {self.changes!r}; expected one of {', '.join(CHANGE_LEVELS)}"
            )
        if self.test_sensor is not None:
            from soar.data.sensor import PRESETS

            if self.test_sensor not in PRESETS:
                raise ValueError(
                    f"unknown test sensor {self.test_sensor!r}; expected one of {', '.join(PRESETS)}"
                )
        if not 0.0 <= self.outside <= 0.5:
            raise ValueError(f"outside must be a fraction of the extent in [0, 0.5], got {self.outside}")
        if self.altitude is not None:
            lo, hi = self.altitude
            if not 20.0 <= lo < hi <= 300.0:
                raise ValueError(f"altitude band must satisfy 20 <= low < high <= 300 m, got {self.altitude}")

    @property
    def is_plain(self) -> bool:
        return self == RealismConfig(applies_to=self.applies_to)

    def applies(self, seq: str) -> bool:
        return not self.is_plain and seq in self.applies_to

    def to_dict(self) -> dict[str, Any]:
        return {
            "imu": None if self.imu is None else self.imu.to_dict(),
            "motion": self.motion,
            "motion_level": None
            if MOTION_LEVELS[self.motion] is None
            else MOTION_LEVELS[self.motion].to_dict(),  # type: ignore[union-attr]
            "changes": self.changes,
            "change_seed": self.change_seed,
            "test_sensor": self.test_sensor,
            "altitude": None if self.altitude is None else list(self.altitude),
            "outside": self.outside,
            "applies_to": list(self.applies_to),
        }


def _imu(bias: float, sigma: str = "overconfident", spikes: float = 0.0) -> RealismConfig:
    return RealismConfig(imu=ImuError(bias_deg=bias, noise_deg=0.1, spike_deg=spikes, sigma=sigma))


PRESETS: dict[str, RealismConfig] = {
    "plain": RealismConfig(),
    "imu-bias-1": _imu(1.0),
    "imu-bias-2": _imu(2.0),
    "imu-bias-3": _imu(3.0),
    "imu-bias-5": _imu(5.0),
    "imu-bias-5-honest": _imu(5.0, "honest"),
    "imu-spikes": _imu(0.5, spikes=4.0),
    "motion-mild": RealismConfig(motion="mild"),
    "motion-strong": RealismConfig(motion="strong"),
    "change-mild": RealismConfig(changes="mild"),
    "change-strong": RealismConfig(changes="strong"),
    "sensor-os1-128": RealismConfig(test_sensor="os1-128"),
    "sensor-spin-16": RealismConfig(test_sensor="spin-16"),
    "sensor-livox-avia": RealismConfig(test_sensor="livox-avia"),
    "altitude-low": RealismConfig(altitude=(30.0, 50.0)),
    "altitude-high": RealismConfig(altitude=(100.0, 150.0)),
    "outside-25": RealismConfig(outside=0.25),
    "everything": RealismConfig(
        imu=ImuError(bias_deg=2.0, noise_deg=0.2, spike_deg=2.0), motion="strong", changes="strong"
    ),
}


def preset(name: str, **overrides: Any) -> RealismConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown realism preset {name!r}; expected one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)


def remap_altitude(alt: float, band: tuple[float, float]) -> float:
    """A plan altitude within the plain 40-85 m band, moved to the same place in ``band``."""
    lo, hi = PLAIN_ALTITUDE
    return band[0] + (alt - lo) / (hi - lo) * (band[1] - band[0])
