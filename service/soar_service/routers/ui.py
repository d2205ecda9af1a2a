"""GET /ui: the live fleet view (read-only). The page (``soar_service/ui/index.html``, no
network beyond this server) polls /ui/fixes every second and draws each map's recent fixes
over its top view. What its JSON holds: map ids and versions, a top-view image, and per fix
its client key, status, confidence, latency, mode and position; never a scan or a token."""

from __future__ import annotations

import asyncio
import base64
import functools
import logging
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter
from fastapi.responses import HTMLResponse

from soar.geometry.surface import SurfaceLayer
from soar.mapconfig import CellMapConfig
from soar.package import read_manifest
from soar_service.rest_deps import LocalizerDep, RegistryDep, SettingsDep

router = APIRouter(prefix="/ui", tags=["ui"], include_in_schema=False)
PAGE = Path(__file__).resolve().parents[1] / "ui" / "index.html"
TOP_PX = 256  # the top view's longer side, pixels
SHOWN = ("map_id", "version", "loaded", "tiles")  # of registry.info
log = logging.getLogger("soar_service.ui")


@router.get("")
async def page() -> HTMLResponse:
    return HTMLResponse(PAGE.read_text(encoding="utf-8"), headers={"Cache-Control": "no-cache"})


@router.get("/maps")
async def maps(registry: RegistryDep) -> dict[str, Any]:
    infos = await asyncio.to_thread(registry.infos)
    return {"maps": [{k: v for k, v in info.items() if k in SHOWN} for info in infos]}


@router.get("/maps/{map_id}/top")
async def top(map_id: str, registry: RegistryDep, settings: SettingsDep) -> dict[str, Any]:
    """The map's top view (PNG, base64) and the world rectangle it covers, [x0, y0, x1, y1]."""
    info = await asyncio.to_thread(registry.info, map_id)  # NOT_FOUND / INVALID_ARGUMENT
    view = await asyncio.to_thread(top_view, settings.store / map_id / info["version"])
    return {"map_id": map_id, "version": info["version"], **(view or {"extent": None, "png": None})}


@router.get("/fixes")
async def fixes(localizer: LocalizerDep) -> dict[str, Any]:
    return {"maps": localizer.fleet.snapshot()}


def surface_layers(version_dir: Path) -> list[tuple[SurfaceLayer, np.ndarray]]:
    """(layer, scene centre) of a cell map or of each tile of a tiled map, from its files: none loaded."""
    manifest = read_manifest(version_dir)
    if manifest.get("method") == "tiles":
        return [layer for e in manifest["tiles"] for layer in surface_layers(version_dir / e["dir"])]
    cfg = CellMapConfig.from_manifest(manifest)
    return [(SurfaceLayer.load(version_dir / cfg.surface, cache=True), cfg.centre)] if cfg.surface else []


@functools.lru_cache(maxsize=16)  # a version directory never changes once written
def top_view(version_dir: Path) -> dict[str, Any] | None:
    """Highest surface point per pixel, dark (low) to light (high); empty pixels transparent."""
    try:
        layers = surface_layers(version_dir)
    except Exception:  # a broken package has no view; it answers its errors where it is served
        log.warning("no top view of %s", version_dir, exc_info=True)
        return None
    if not layers:
        return None
    xyz = np.concatenate([layer.centroid.astype(np.float64) + centre for layer, centre in layers])
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    cell = max(float((hi - lo).max()) / TOP_PX, 1e-3)
    w, h = (np.floor((hi - lo) / cell).astype(int) + 1).clip(1, TOP_PX)
    col = np.minimum(((xyz[:, 0] - lo[0]) / cell).astype(int), w - 1)
    row = h - 1 - np.minimum(((xyz[:, 1] - lo[1]) / cell).astype(int), h - 1)  # north up
    height = np.full((h, w), -np.inf)
    np.maximum.at(height, (row, col), xyz[:, 2])
    seen = np.isfinite(height)
    t = (np.where(seen, height, 0.0) - height[seen].min()) / max(float(np.ptp(height[seen])), 1e-6)
    rgb = np.array([25, 45, 70]) + t[..., None] * np.array([200, 200, 170])
    rgba = np.dstack([rgb, np.where(seen, 255, 0)]).astype(np.uint8)
    extent = [float(lo[0]), float(lo[1]), float(lo[0] + w * cell), float(lo[1] + h * cell)]
    return {"extent": extent, "png": base64.b64encode(png_bytes(rgba)).decode("ascii")}


def png_bytes(rgba: np.ndarray) -> bytes:
    """An (h, w, 4) uint8 image as PNG (8-bit RGBA, no filter)."""
    h, w, _ = rgba.shape
    raw = np.hstack([np.zeros((h, 1), np.uint8), rgba.reshape(h, w * 4)]).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0)  # 8-bit RGBA
    chunks = ((b"IHDR", header), (b"IDAT", zlib.compress(raw)), (b"IEND", b""))
    return b"\x89PNG\r\n\x1a\n" + b"".join(chunk(tag, data) for tag, data in chunks)
