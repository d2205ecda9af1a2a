"""Network configurations: the paper's sizes and a CPU-sized one, plus the ablation switches."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from soar_paper.geometry import GeometryConfig

FORMS = ("soar", "literal")


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of SoarNet. Level 0 holds the first (softmax-free) LoSWAtt; stage s pools into
    level s+1 and runs ``blocks[s]`` LoSWAtt blocks there.

    form: "literal" is the paper's equations in a pre-norm residual block (values from
    features only); "soar" feeds the invariant window tokens into the values as well as the
    bias and normalizes the first layer's output without the constant residual.
    """

    form: str = "soar"
    init_dim: int = 64
    init_heads: int = 2
    dims: tuple[int, ...] = (128, 256, 512)
    heads: tuple[int, ...] = (4, 8, 16)
    blocks: tuple[int, ...] = (2, 2, 4)
    pos_dim: int = 16  # D2 per head of the positional bias
    token_hidden: int = 32
    mlp_ratio: int = 2
    head_width: int = 1024
    head_layers: int = 6
    xyz_input: bool = False
    first_softmax: bool = False
    no_pos: bool = False
    first_orders: int = 1  # orders the first layer averages over (less dependence on one curve)
    # the head reads the direction of the feature only (L2-normalised, times sqrt(C)): what
    # a contrastively pretrained encoder makes distinct (soar.fastmap.contrastive)
    head_norm: bool = False

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise ValueError(f"form must be one of {FORMS}, got {self.form!r}")
        if not len(self.dims) == len(self.heads) == len(self.blocks):
            raise ValueError("dims, heads and blocks need one entry per stage")
        for d, h in [(self.init_dim, self.init_heads), *zip(self.dims, self.heads, strict=True)]:
            if d % h:
                raise ValueError(f"dim {d} is not divisible by {h} heads")
        if self.first_orders < 1:
            raise ValueError("first_orders must be >= 1")
        if self.head_layers < 1:
            raise ValueError("head_layers must be >= 1")

    @property
    def num_levels(self) -> int:
        return 1 + len(self.dims)

    def orders_per_level(self, available: int = 4) -> tuple[int, ...]:
        return (min(self.first_orders, available), *(min(b, available) for b in self.blocks))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


PAPER = ModelConfig()
CPU = ModelConfig(
    init_dim=64,
    init_heads=4,
    dims=(64, 96, 128),
    heads=(4, 4, 8),
    blocks=(1, 1, 2),
    pos_dim=8,
    token_hidden=32,
    head_width=256,
    head_layers=3,
)
# The shared encoder of fast map building: the cpu sizes with a far wider context. A 32-beam
# scan from 40-85 m leaves about one point per fine voxel (0.3 m and 0.6 m levels hold
# nearly the same tokens), so a 9- or 17-token window sees a stretch of one scan line, while
# places become distinct only over tens of metres (docs/mapping.md). A 0.6 m first level
# gives a 4.8 m coarse level of about 900 tokens, where 257-token windows see a quarter of
# the scan, for the cost of the cpu config at 0.3 m.
CPU_CTX = replace(CPU, blocks=(1, 1, 3))
NAMED = {
    "paper": (PAPER, (8, 8, 8, 16), 0.3),
    "cpu": (CPU, (4, 4, 4, 8), 0.3),
    "cpu-ctx": (CPU_CTX, (4, 4, 16, 128), 0.6),
}


def named_config(
    name: str, form: str | None = None, voxel_size: float | None = None, **switches: bool
) -> tuple[ModelConfig, GeometryConfig]:
    """(model config, matching geometry config) of a named configuration; ``voxel_size``
    overrides the configuration's first voxel."""
    if name not in NAMED:
        raise ValueError(f"unknown config {name!r}; choose from {sorted(NAMED)}")
    model, half_windows, default_voxel = NAMED[name]
    voxel_size = default_voxel if voxel_size is None else voxel_size
    model = replace(model, **({"form": form} if form else {}))
    # the soar form averages its first layer over all four curves (see docs/model.md)
    model = replace(model, first_orders=4 if model.form == "soar" else 1, **switches)
    geom = GeometryConfig(
        voxel_size=voxel_size, half_windows=half_windows, orders_per_level=model.orders_per_level()
    )
    return model, geom
