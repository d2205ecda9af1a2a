"""Steps every map build shares: frame selection with held-out frames, the phase timer that
prints progress, the manifest's metrics and its sensor record.

``soar.mapbuild`` (the command), ``soar.cellmap.build`` and ``soar_paper.build`` import these;
nothing here imports a build, so the builds form no import cycle.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import typer

# -- frame selection ---------------------------------------------------------------------------


class FrameSubset:
    """A view of some frames of a sequence (the evaluation code reads ``len``, ``[i]``, ``name``)."""

    def __init__(self, seq: Any, indices: list[int], name: str) -> None:
        self.seq, self.indices, self.name = seq, indices, name

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> Any:
        return self.seq[self.indices[i]]


def is_held_out(index: int, holdout_every: int) -> bool:
    """Frames kept out of training to calibrate the confidence (every k-th, offset so frame 0 trains)."""
    return holdout_every > 0 and index % holdout_every == holdout_every - 1


def held_out_subsets(paths: list[Path], holdout_every: int) -> list[FrameSubset]:
    from soar.data.sequence import open_sequence

    subsets = []
    for p in paths:
        seq = open_sequence(p)
        idx = [i for i in range(len(seq)) if is_held_out(i, holdout_every)]
        if idx:
            subsets.append(FrameSubset(seq, idx, f"{Path(p).name}-holdout"))
    return subsets


# -- metrics for the manifest --------------------------------------------------------------------

SUMMARY_KEYS = ("sr", "recall_5m", "rte_m", "rre_deg", "mean_t_m", "mean_r_deg", "median_t_m", "median_r_deg")


def flat_metrics(summary: dict[str, Any]) -> dict[str, float]:
    """Manifest metrics: frame-weighted overall figures, per-sequence ones, calibration."""
    seqs = summary["sequences"]
    out: dict[str, float] = {}
    total = sum(s["frames"] for s in seqs.values())
    out["frames"] = float(total)
    for key in SUMMARY_KEYS:
        if key.startswith("median"):
            continue  # medians do not average; per-sequence medians below
        vals = [(s[key], s["frames"]) for s in seqs.values() if s.get(key) is not None]
        vals = [(v, n) for v, n in vals if isinstance(v, int | float) and math.isfinite(v)]
        if vals and total:
            out[key] = float(sum(v * n for v, n in vals) / sum(n for _, n in vals))
    for name, s in seqs.items():
        for key in SUMMARY_KEYS:
            v = s.get(key)
            if isinstance(v, int | float) and math.isfinite(v):
                out[f"{key}_{name}"] = float(v)

    def finite(key: str) -> list[float]:
        vals = [s.get(key) for s in seqs.values()]
        return [float(v) for v in vals if isinstance(v, int | float) and math.isfinite(v)]

    # A sequence with no solved frame has no median: it is left out rather than stored as NaN,
    # which JSON cannot carry.
    meds_t, meds_r = finite("median_t_m"), finite("median_r_deg")
    if meds_t:
        out["median_t_m"] = float(max(meds_t))  # the worst sequence: what a user can count on
        out["median_r_deg"] = float(max(meds_r))
    cal = summary.get("calibration", {})
    for key in ("ece", "brier", "auroc"):
        v = cal.get(key)
        if isinstance(v, int | float) and math.isfinite(v):
            out[key] = float(v)
    return out


# -- progress and records ----------------------------------------------------------------------


@dataclass
class Phase:
    """Prints a phase's start and its elapsed time; keeps the timings for the report."""

    timings: dict[str, float]
    name: str

    def __enter__(self) -> Phase:
        typer.secho(f"[{self.name}] ...", fg=typer.colors.CYAN, err=True)
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.timings[self.name] = time.perf_counter() - self.t0
        typer.secho(f"[{self.name}] done in {self.timings[self.name]:.1f} s", fg=typer.colors.CYAN, err=True)


def sensor_of(scene_dir: Path, seq: str) -> dict[str, Any]:
    path = Path(scene_dir) / seq / "sensor.json"
    if not path.is_file():
        return {}
    sensor = json.loads(path.read_text())
    out = {k: sensor[k] for k in ("preset", "min_range", "max_range", "beams", "columns") if k in sensor}
    return out or sensor


def split_list(text: str) -> list[str]:
    """``"01, 02"`` -> ``["01", "02"]``."""
    return [s.strip() for s in text.split(",") if s.strip()]
