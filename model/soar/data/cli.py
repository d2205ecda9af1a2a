"""`soar data synth` and `soar data stats`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

data_app = typer.Typer(help="Synthetic UAV LiDAR benchmark and data-set statistics.", no_args_is_help=True)


@data_app.command("synth")
def synth(
    out: Path = typer.Option(Path("data/synth"), "--out", help="Output folder (one sub-folder per scene)."),
    scenes: str = typer.Option("lab,campus,town,road", help="Comma-separated scene kinds."),
    seed: int = typer.Option(0, help="Seed: the same seed gives identical bytes."),
    preset: str = typer.Option("os1-32-512", help="Sensor preset: os1-128 or os1-32-512."),
    extent: float = typer.Option(320.0, help="Scene extent in metres (square)."),
    frames: int = typer.Option(
        None,
        "--frames",
        help="Stored frames per sequence (default: 200 at 320 m, more over larger scenes so the "
        "flights cover them; soar.data.flights.coverage).",
    ),
    rate: float = typer.Option(1.0, "--rate", help="Stored frames per second of flight."),
    realism: str = typer.Option(
        "plain", "--realism", help="Realism preset of the test flights (docs/realism.md), e.g. imu-bias-2."
    ),
    imu_bias: float = typer.Option(None, "--imu-bias", help="Test flights: IMU tilt bias in degrees (0-5)."),
    imu_noise: float = typer.Option(0.1, "--imu-noise", help="With --imu-bias: per-frame noise (deg)."),
    imu_spikes: float = typer.Option(
        0.0, "--imu-spikes", help="With --imu-bias: spike size in manoeuvres (deg)."
    ),
    imu_sigma: str = typer.Option(
        "overconfident",
        "--imu-sigma",
        help="With --imu-bias: reported sigma, honest or overconfident (0.3 deg).",
    ),
    motion: str = typer.Option(None, "--motion", help="Test flights: sweep motion none, mild or strong."),
    changes: str = typer.Option(None, "--changes", help="Test flights: world change none, mild or strong."),
    change_seed: int = typer.Option(None, "--change-seed", help="Seed of the world change."),
    test_sensor: str = typer.Option(None, "--test-sensor", help="Test flights: another sensor preset."),
    altitude: str = typer.Option(None, "--altitude", help="Test flights: altitude band LOW-HIGH in metres."),
    outside: float = typer.Option(
        None, "--outside", help="Test flights: shifted by this fraction of the extent (partly unmapped)."
    ),
    sequences: str = typer.Option("01,02,03,04", "--sequences", help="Which sequences to write."),
    survey: Path = typer.Option(
        None, "--survey", help="A real LiDAR survey (LAS/LAZ/E57/PLY/PCD): the scene is its DSM mesh."
    ),
    survey_units: str = typer.Option("auto", "--survey-units", help="Survey units: auto, m or ft."),
    bounds: str = typer.Option(
        None,
        "--bounds",
        help="With --survey: XMIN,YMIN,XMAX,YMAX, the part read (the file's own units, CRS).",
    ),
    platform: str = typer.Option(
        "uav", "--platform", help="uav, or ground-car / ground-walk: an upright sensor on open ground."
    ),
) -> None:
    """Generate scenes, UAV flights (01, 02 train; 03, 04 test) and simulated scans."""
    from soar.data.synth import SynthConfig

    seqs = _checked_sequences(preset, sequences)
    if frames is None:
        from soar.data.flights import coverage

        frames = coverage(extent).frames
    try:
        real = _realism(realism, imu_bias, imu_noise, imu_spikes, imu_sigma, motion, changes, change_seed,
                        test_sensor, altitude, outside)  # fmt: skip
        kinds = () if survey is not None else tuple(s.strip() for s in scenes.split(",") if s.strip())
        cfg = SynthConfig(kinds, seed, preset, extent, frames, rate, real, platform)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    _synth_all(list(cfg.scenes) if survey is None else [survey], out, cfg, seqs, survey_units, bounds)


def _checked_sequences(preset: str, sequences: str) -> tuple[str, ...]:
    """The sequences to write (``--sequences``), once they and ``--preset`` are known to be valid:
    a usage error comes before any scene is built."""
    from soar.data.sensor import PRESETS
    from soar.data.synth import TEST, TRAIN

    if preset not in PRESETS:
        raise typer.BadParameter(
            f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}", param_hint="--preset"
        )
    seqs = tuple(s.strip() for s in sequences.split(",") if s.strip())
    if not seqs or set(seqs) - set(TRAIN + TEST):
        raise typer.BadParameter(
            f"sequences must be among {', '.join(TRAIN + TEST)}", param_hint="--sequences"
        )
    return seqs


def _synth_all(
    jobs: list[str | Path], out: Path, cfg: Any, seqs: tuple[str, ...], survey_units: str, bounds: str | None
) -> None:
    """Every job in turn (the scene kinds, or the one survey tile), then what was written in how long."""
    import time

    t0 = time.perf_counter()
    for kind in jobs:
        _synth_one(kind, out, cfg, seqs, survey_units, bounds)
    typer.echo(
        f"wrote {len(jobs)} scenes x {len(seqs)} sequences to {out} in {time.perf_counter() - t0:.1f} s"
    )


def _synth_one(
    kind: str | Path, out: Path, cfg: Any, seqs: tuple[str, ...], survey_units: str, bounds: str | None
) -> None:
    """One scene kind (or the survey tile, a Path) under ``out`` with its progress bar, then its
    triangles and points per frame."""
    from tqdm import tqdm

    from soar.data.synth import synth_scene

    name = kind if isinstance(kind, str) else "survey"
    with tqdm(total=len(seqs) * cfg.frames, desc=f"{name:>6}", unit="frame") as bar:
        try:
            if isinstance(kind, str):
                summary = synth_scene(kind, out, cfg, on_frame=bar.update, sequences=seqs)
            else:
                from soar.data.survey import synth_survey

                summary = synth_survey(
                    kind, out, cfg, units=survey_units, bounds=bounds, on_frame=bar.update, sequences=seqs
                )
        except (ValueError, OSError) as exc:
            raise typer.BadParameter(str(exc)) from exc
    pts = summary["points"]
    typer.echo(
        f"{summary['scene']}: {summary['triangles']} triangles, "
        + ", ".join(f"{s} {pts[s] / cfg.frames:.0f} pts/frame" for s in seqs)
    )


def _realism(
    name, imu_bias, imu_noise, imu_spikes, imu_sigma, motion, changes, change_seed, test_sensor, altitude,
    outside=None,
):  # fmt: skip
    """A realism preset with the flags given on top of it."""
    from soar.data.imu import ImuError
    from soar.data.realism import preset

    given = dict(
        motion=motion, changes=changes, change_seed=change_seed, test_sensor=test_sensor, outside=outside
    )
    over: dict = {k: v for k, v in given.items() if v is not None}
    if imu_bias is not None:
        over["imu"] = ImuError(bias_deg=imu_bias, noise_deg=imu_noise, spike_deg=imu_spikes, sigma=imu_sigma)
    if altitude is not None:
        try:
            lo, hi = (float(v) for v in altitude.split("-"))
        except ValueError:
            raise ValueError(
                f"--altitude must be LOW-HIGH in metres, e.g. 100-150, got {altitude!r}"
            ) from None
        over["altitude"] = (lo, hi)
    return preset(name, **over)


@data_app.command("stats")
def stats(
    data: Path = typer.Argument(
        ..., help="Benchmark folder (as written by `soar data synth`) or one scene folder."
    ),
    scene: str = typer.Option("", "--scene", help="Comma-separated scenes (default: all)."),
    out: Path = typer.Option(None, "--out", help="Where stats.json and the plots go (default DATA/stats)."),
    revisit_radius: float = typer.Option(10.0, help="Revisit: a training frame within this distance (m)."),
    topic: str = typer.Option(None, "--topic", help="The bags' PointCloud2 topic (where they have several)."),
) -> None:
    """Overlap, position/yaw offset, revisit rate and curvature of test vs training sequences."""
    from soar.data.recording import BAG_TOPIC
    from soar.data.statistics import run_stats

    token = BAG_TOPIC.set(topic)
    try:
        run_stats(data, [s for s in scene.split(",") if s], out, revisit_radius)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    finally:
        BAG_TOPIC.reset(token)


def register(app: typer.Typer) -> None:
    """Add `soar data ...` to the root app."""
    app.add_typer(data_app, name="data")
