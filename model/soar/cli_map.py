"""`soar localize`: one scan against a map package, in process."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:  # hints only: the command imports its dependencies when it runs
    import numpy as np

    from soar.geometry.gravity import GravityPrior


def localize_cmd(
    scan: Path = typer.Argument(
        ...,
        help="Scan: .pcd, .ply, KITTI .bin, .npy, a codec payload (.soar), or a recording "
        "(Ouster .pcap/.osf, ROS 2 .mcap: see --frame).",
    ),
    frame: int = typer.Option(0, "--frame", help="Which frame of a recording (0 = the first)."),
    topic: str = typer.Option(None, "--topic", help="A bag's PointCloud2 topic (where it has several)."),
    map_dir: Path = typer.Option(None, "--map", help="Map version or map directory (default: the demo map)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    gravity: str = typer.Option(
        None, "--gravity", help="The IMU's gravity: down vector x,y,z in the sensor frame."
    ),
    roll_pitch: str = typer.Option(
        None, "--roll-pitch", help="The IMU's attitude instead: roll,pitch in degrees."
    ),
    gravity_sigma_deg: float = typer.Option(1.0, help="1-sigma of the gravity prior in degrees."),
) -> None:
    """Localize one scan against a map package, in process (no server).

    Without --gravity or --roll-pitch, gravity comes from a recording's IMU where it has
    one, else it is estimated from the scan itself.
    """
    from soar.assets import demo_map_dir
    from soar.mappkg import MapError, open_map
    from soar_client.codec import CodecError
    from soar_client.pointfiles import PointFileError

    try:
        prior = _gravity_prior(gravity, roll_pitch, gravity_sigma_deg)
        model = open_map(map_dir or demo_map_dir())
        points, prior = _read_scan(scan, frame, prior, gravity_sigma_deg, topic)
        result = model.localize(points, gravity=prior)
    except (MapError, CodecError, PointFileError, ValueError, OSError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    out = _answer(model, result)
    if as_json:
        typer.echo(json.dumps(out, indent=2))
    else:
        _print_table(out, f"{scan.name} in {model.map_id}@{model.version}")
    # Exit 0 only for a pose one may act on: UNCERTAIN (below the map's threshold) 4, FAILED 3.
    code = {"localized": 0, "uncertain": 4}.get(result.status, 3)
    if code:
        raise typer.Exit(code)


def _gravity_prior(gravity: str | None, roll_pitch: str | None, sigma_deg: float) -> GravityPrior | None:
    """The IMU's gravity from --gravity (a down vector) or --roll-pitch (degrees); None without either."""
    from soar.geometry.gravity import GravityPrior

    if gravity and roll_pitch:
        raise ValueError("give --gravity or --roll-pitch, not both")
    if gravity:
        return GravityPrior(tuple(float(v) for v in gravity.split(",")), sigma_deg)
    if roll_pitch:
        roll, pitch = (float(v) for v in roll_pitch.split(","))
        return GravityPrior.from_roll_pitch(roll, pitch, sigma_deg)
    return None


def _read_scan(
    scan: Path, frame: int, prior: GravityPrior | None, sigma_deg: float, topic: str | None = None
) -> tuple[np.ndarray, GravityPrior | None]:
    """The scan's points and the gravity prior to send with them: a recording's own IMU gravity
    where the command line gave none."""
    from soar.data.recording import is_recording, read_frame
    from soar.geometry.gravity import GravityPrior
    from soar_client.codec import decode
    from soar_client.pointfiles import read_points

    if is_recording(scan):
        recorded = read_frame(scan, frame, topic)
        if prior is None and recorded.gravity is not None:
            prior = GravityPrior(tuple(float(v) for v in recorded.gravity), sigma_deg)
        return recorded.points, prior
    return (decode(scan.read_bytes()) if scan.suffix == ".soar" else read_points(scan)), prior


def _answer(model: Any, result: Any) -> dict[str, Any]:
    """What `soar localize` prints: the map, the outcome, the pose (translation and quaternion)."""
    from soar.rotations import matrix_to_quaternion

    q = matrix_to_quaternion(result.pose[:3, :3])
    return {
        "map_id": model.map_id,
        "map_version": model.version,
        "success": result.success,
        "status": result.status,
        "mode": result.mode,
        "translation": [float(v) for v in result.pose[:3, 3]],
        "quaternion_wxyz": [float(v) for v in q],
        "inlier_ratio": result.inlier_ratio,
        "num_inliers": result.num_inliers,
        "num_correspondences": result.num_correspondences,
        "confidence": result.confidence,
        "gravity_source": result.gravity_source,
        "timings_ms": result.timings,
    }


def _print_table(out: dict, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_header=False)
    for key, value in out.items():
        if isinstance(value, list):
            value = ", ".join(f"{v:.3f}" for v in value)
        elif isinstance(value, dict):
            value = ", ".join(f"{k} {v:.1f}" for k, v in value.items())
        elif isinstance(value, float):
            value = f"{value:.3f}"
        table.add_row(key, str(value))
    Console().print(table)


def register(app: typer.Typer) -> None:
    app.command("localize")(localize_cmd)
