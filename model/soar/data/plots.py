"""Plots of the data-set statistics (matplotlib, Agg: no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _height_map(mesh: Path, cell: float = 5.0):
    """Max height of mesh vertices per cell (coarser than the 2.5 m terrain grid, so no cell is empty)."""
    from soar_client.pointfiles import read_points

    v = read_points(mesh, "ply").astype(np.float64)
    lo, hi = v[:, :2].min(0), v[:, :2].max(0)
    shape = np.ceil((hi - lo) / cell).astype(int) + 1
    ij = ((v[:, :2] - lo) / cell).astype(int)
    grid = np.full(shape[::-1], np.nan)
    np.fmax.at(grid, (ij[:, 1], ij[:, 0]), v[:, 2])
    return grid, (lo[0], hi[0], lo[1], hi[1])


def plot_trajectories(data: Path, trajectories: dict[str, dict[str, np.ndarray]], path: Path) -> None:
    """Top view per scene: height map in grey, trajectories coloured by altitude."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(trajectories)
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 5.2), squeeze=False)
    zs = np.concatenate([p[:, 2] for seqs in trajectories.values() for p in seqs.values()])
    norm = plt.Normalize(zs.min(), zs.max())
    markers = {"01": "o", "02": "s", "03": "^", "04": "v"}
    sc = None
    for ax, (scene, seqs) in zip(axes[0], trajectories.items(), strict=True):
        mesh = (data / scene / "mesh.ply") if (data / scene).is_dir() else data / "mesh.ply"
        if mesh.exists():
            grid, ext = _height_map(mesh)
            ax.imshow(grid, origin="lower", extent=ext, cmap="Greys_r", alpha=0.8)
        for name, p in seqs.items():
            ax.plot(
                p[:, 0], p[:, 1], lw=0.6, color="tab:blue" if name in ("01", "02") else "tab:red", alpha=0.6
            )
            sc = ax.scatter(p[:, 0], p[:, 1], c=p[:, 2], s=6, marker=markers.get(name, "o"), cmap="viridis",
                            norm=norm, label=name)  # fmt: skip
        ax.set_title(f"{scene} (blue: train, red: test)")
        ax.set_aspect("equal")
        ax.legend(fontsize=7, loc="upper right")
    if sc is not None:
        fig.colorbar(sc, ax=axes[0].tolist(), label="sensor z (m)", shrink=0.8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_histograms(pooled: dict[str, np.ndarray], path: Path) -> None:
    """Distributions of overlap, position offset, yaw offset and curvature over all test frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = pooled["curvature"][np.isfinite(pooled["curvature"])]
    panels = [
        ("overlap ratio", pooled["overlap"], np.linspace(0, 1, 21)),
        ("position offset (m)", pooled["position_offset_m"], 30),
        ("yaw offset (deg)", pooled["yaw_offset_deg"], np.linspace(-180, 180, 37)),
        ("curvature (1/m)", np.clip(k, 0, 0.2), np.linspace(0, 0.2, 41)),
    ]
    fig, axes = plt.subplots(1, 4, figsize=(18, 3.6))
    for ax, (title, values, bins) in zip(axes, panels, strict=True):
        ax.hist(values, bins=bins, color="tab:blue", edgecolor="white")
        ax.set_title(title)
        ax.set_ylabel("frames")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
