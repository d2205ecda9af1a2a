"""Export a trained network to ONNX and write it as a map package.

The graph takes the arrays of ``FrameGeometry.as_arrays()`` (dense tensors with dynamic
point counts) and returns ``offsets`` from the scene centre; everything discrete stays in
``soar.geometry``. Exported with the legacy TorchScript-based exporter, which handles the
dynamic point count of the window attention (see docs/design.md).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from soar.data.samples import synthetic_scan
from soar.package import SCHEMA_VERSION, new_version, write_map_package
from soar_paper.geometry import GeometryConfig, preprocess
from soar_paper.nn.predict import to_tensors

OPSET = 17
__all__ = ["export_map", "export_onnx", "onnx_parity", "synthetic_scan"]


class _PositionalInputs(torch.nn.Module):
    """ONNX export passes tensors positionally; the network takes a dict of named arrays."""

    def __init__(self, net: torch.nn.Module, names: list[str]) -> None:
        super().__init__()
        self.net = net
        self.names = names

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return self.net(dict(zip(self.names, tensors, strict=True)))


def _dynamic_axes(a: dict[str, np.ndarray], b: dict[str, np.ndarray], names: list[str]) -> dict:
    """Axes whose size differs between two scans of different size are the dynamic ones."""
    axes: dict[str, dict[int, str]] = {}
    for name in names:
        sa, sb = a[name].shape, b[name].shape
        if len(sa) != len(sb):
            raise ValueError(f"input {name} changes rank between scans: {sa} vs {sb}")
        dyn = {i: f"{name}_d{i}" for i, (x, y) in enumerate(zip(sa, sb, strict=True)) if x != y}
        if dyn:
            axes[name] = dyn
    return axes


@dataclass
class ExportResult:
    onnx_path: Path
    input_names: list[str]
    parity_max_abs_m: float


def export_onnx(
    net: torch.nn.Module, geometry: GeometryConfig, out_path: Path, *, check_parity: bool = True
) -> ExportResult:
    """Trace ``net`` to ONNX at ``out_path``; verify onnxruntime against torch on a fresh scan."""
    net = net.eval()
    names = list(net.input_names)
    small = preprocess(synthetic_scan(3000, seed=1), geometry).as_arrays()
    large = preprocess(synthetic_scan(6000, seed=2), geometry).as_arrays()
    axes = _dynamic_axes(small, large, names)
    axes["offsets"] = {0: "coarse_points"}
    wrapper = _PositionalInputs(net, names)
    out_path = Path(out_path)
    with torch.no_grad():
        torch.onnx.export(
            wrapper,
            tuple(to_tensors(large, names).values()),
            str(out_path),
            input_names=names,
            output_names=["offsets"],
            dynamic_axes=axes,
            opset_version=OPSET,
            dynamo=False,
        )
    parity = float("nan")
    if check_parity:
        parity = onnx_parity(net, out_path, preprocess(synthetic_scan(4500, seed=3), geometry).as_arrays())
    return ExportResult(out_path, names, parity)


def onnx_parity(net: torch.nn.Module, onnx_path: Path, arrays: dict[str, np.ndarray]) -> float:
    """Largest absolute difference (metres) between torch and onnxruntime offsets."""
    import onnxruntime as ort

    names = list(net.input_names)
    with torch.no_grad():
        ref = net(to_tensors(arrays, names)).numpy()
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    (got,) = sess.run(["offsets"], {n: arrays[n] for n in names})
    return float(np.max(np.abs(ref.astype(np.float64) - got.astype(np.float64))))


def build_manifest(
    *,
    map_id: str,
    net: torch.nn.Module,
    geometry: GeometryConfig,
    scene_centre: np.ndarray,
    config_name: str,
    input_names: list[str],
    sensor: dict[str, Any] | None = None,
    training: dict[str, Any] | None = None,
) -> dict[str, Any]:
    from datetime import UTC, datetime

    from soar.pose import Confidence, RansacParams

    return {
        "schema_version": SCHEMA_VERSION,
        "method": "network",
        "map_id": map_id,
        "version": "",
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "model": {
            "file": "model.onnx",
            "sha256": "",
            "config": config_name,
            "parameters": int(sum(p.numel() for p in net.parameters())),
            "inputs": input_names,
            "outputs": ["offsets"],
            "opset": OPSET,
        },
        "geometry": geometry.to_dict(),
        "scene_centre": [float(c) for c in np.asarray(scene_centre, dtype=np.float64)],
        "ransac": RansacParams().to_dict(),
        "confidence": Confidence().to_dict(),
        "sensor": sensor or {},
        "limits": {"min_points": 100, "max_points": 400_000},
        "training": training or {},
        "metrics": {},
    }


def export_map(
    net: torch.nn.Module,
    geometry: GeometryConfig,
    scene_centre: np.ndarray,
    store: Path,
    map_id: str,
    *,
    config_name: str,
    version: str | None = None,
    **manifest_fields: Any,
) -> tuple[Path, ExportResult]:
    """Export ``net`` and write ``store/map_id/<version>/`` atomically. Returns the version dir."""
    with tempfile.TemporaryDirectory() as tmp:
        result = export_onnx(net, geometry, Path(tmp) / "model.onnx")
        manifest = build_manifest(
            map_id=map_id,
            net=net,
            geometry=geometry,
            scene_centre=scene_centre,
            config_name=config_name,
            input_names=result.input_names,
            **manifest_fields,
        )
        manifest["model"]["parity_max_abs_m"] = result.parity_max_abs_m
        path = write_map_package(store, manifest, result.onnx_path, version=version or new_version())
    return path, result
