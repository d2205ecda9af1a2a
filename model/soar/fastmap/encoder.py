"""The shared encoder: SoarNet without its regression head, saved, checksummed and loaded.

The encoder file holds the model and geometry configs and every weight of SoarNet except
``head.*`` (and the per-map ``target_scale``). A sha256 file next to it is checked at load, so
a map is never built on a corrupted or silently swapped encoder.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from soar.geometry import GeometryConfig
from soar.nn.checkpoint import save_atomic
from soar.nn.config import ModelConfig
from soar.nn.model import SoarNet

FORMAT = "soar-encoder"
VERSION = 1
ASSET_DIR = Path(__file__).resolve().parent.parent / "assets" / "encoder"
ENCODER_FILE = "encoder.pt"


def shipped_encoder_path() -> Path:
    return ASSET_DIR / ENCODER_FILE


def is_head_key(key: str) -> bool:
    return key.startswith("head.") or key == "target_scale"


def encoder_state(net: SoarNet) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in net.state_dict().items() if not is_head_key(k)}


def make_head(in_dim: int, width: int, layers: int) -> nn.Sequential:
    """The regression head exactly as SoarNet builds it (same layer indices, so weights swap in)."""
    mods: list[nn.Module] = []
    w = in_dim
    for _ in range(layers - 1):
        mods += [nn.Linear(w, width), nn.GELU()]
        w = width
    mods.append(nn.Linear(w, 3))
    return nn.Sequential(*mods)


def sha256_of(path: str | Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class Encoder:
    model_config: ModelConfig
    geometry_config: GeometryConfig
    state_dict: dict[str, torch.Tensor]
    extra: dict[str, Any] = field(default_factory=dict)
    sha256: str = ""

    @property
    def feature_dim(self) -> int:
        return self.model_config.dims[-1]

    def build(
        self, head_width: int | None = None, head_layers: int | None = None, head_norm: bool | None = None
    ) -> SoarNet:
        """A SoarNet with these encoder weights and a fresh head of the given size."""
        cfg = replace(
            self.model_config,
            head_width=head_width or self.model_config.head_width,
            head_layers=head_layers or self.model_config.head_layers,
            head_norm=self.model_config.head_norm if head_norm is None else head_norm,
        )
        net = SoarNet(cfg, self.geometry_config)
        missing, unexpected = net.load_state_dict(self.state_dict, strict=False)
        bad = [k for k in missing if not is_head_key(k)] + list(unexpected)
        if bad:
            raise ValueError(f"encoder weights do not fit this SoarNet (e.g. {bad[:3]}); rebuild the encoder")
        return net.eval()


def random_encoder(model_config: ModelConfig, geometry_config: GeometryConfig, seed: int = 0) -> Encoder:
    """An untrained encoder (the baseline a pretrained one has to beat)."""
    torch.manual_seed(seed)
    net = SoarNet(model_config, geometry_config)
    return Encoder(model_config, geometry_config, encoder_state(net), {"random_seed": seed})


def save_encoder(path: str | Path, enc: Encoder) -> str:
    """Write the encoder atomically plus ``<file>.sha256``; returns the checksum."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "model_config": enc.model_config.to_dict(),
        "geometry_config": enc.geometry_config.to_dict(),
        "state_dict": {k: v.contiguous() for k, v in enc.state_dict.items()},
        "extra": enc.extra,
    }
    save_atomic(blob, path)
    digest = sha256_of(path)
    path.with_name(path.name + ".sha256").write_text(f"{digest}  {path.name}\n")
    return digest


def load_encoder(path: str | Path | None = None, verify: bool = True) -> Encoder:
    """Load an encoder (default: the shipped one); checks the sha256 file next to it."""
    path = Path(path) if path else shipped_encoder_path()
    if not path.is_file():
        raise FileNotFoundError(f"no encoder at {path}; build one with `soar encoder train`")
    digest = sha256_of(path)
    if verify:
        sums = path.with_name(path.name + ".sha256")
        if not sums.is_file():
            raise ValueError(f"{path}: checksum file {sums.name} is missing")
        expected = sums.read_text().split()[0] if sums.read_text().split() else ""
        if expected != digest:
            raise ValueError(f"{path}: sha256 {digest} does not match {sums.name} ({expected})")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise ValueError(f"{path} is not a readable encoder: {exc}") from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT or blob.get("version") != VERSION:
        raise ValueError(f"{path} is not a SOAR encoder of version {VERSION}")
    return Encoder(
        ModelConfig.from_dict(blob["model_config"]),
        GeometryConfig.from_dict(blob["geometry_config"]),
        blob["state_dict"],
        blob.get("extra") or {},
        digest,
    )
