"""Preprocessing parameters shared by training, export and serving (stored with every model)."""

from __future__ import annotations

from dataclasses import dataclass

from soar.manifest_params import ManifestParams

ORDER_NAMES = ("z", "z-trans", "hilbert", "hilbert-trans")


@dataclass(frozen=True)
class GeometryConfig(ManifestParams):
    """How a scan becomes network inputs.

    Level 0 is the voxel grid; each further level pools the previous one with kernel 2
    (grid coordinates halved). ``half_windows[l]`` is the half window k of level l (a window
    holds 2k+1 tokens), ``orders_per_level[l]`` how many of ``orders`` (cycled across the
    blocks of that level) the network needs there.
    """

    KIND = "geometry config keys"

    voxel_size: float = 0.3
    half_windows: tuple[int, ...] = (8, 8, 8, 16)
    orders_per_level: tuple[int, ...] = (1, 2, 2, 4)
    orders: tuple[str, ...] = ORDER_NAMES
    grid_bits: int = 16
    min_points: int = 16
    max_points: int = 2_000_000

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        if len(self.half_windows) == 0 or len(self.half_windows) != len(self.orders_per_level):
            raise ValueError("half_windows and orders_per_level need one entry per level")
        if any(k < 1 for k in self.half_windows):
            raise ValueError(f"half windows must be >= 1, got {self.half_windows}")
        bad = [o for o in self.orders if o not in ORDER_NAMES]
        if bad or not self.orders:
            raise ValueError(f"unknown orders {bad}; choose from {ORDER_NAMES}")
        if any(not 1 <= n <= len(self.orders) for n in self.orders_per_level):
            raise ValueError(f"orders_per_level must be in 1..{len(self.orders)}")
        # 3 * bits must fit a signed int64 code
        if not len(self.half_windows) <= self.grid_bits <= 21:
            raise ValueError(f"grid_bits must be in {len(self.half_windows)}..21, got {self.grid_bits}")

    @property
    def num_levels(self) -> int:
        return len(self.half_windows)

    def level_voxel(self, level: int) -> float:
        """Edge length of a cell at ``level`` in metres."""
        return self.voxel_size * (1 << level)
