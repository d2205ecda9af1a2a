"""/v1/admin/maps/{map_id}/load|unload|reload: every route needs the admin token."""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Depends

from soar_service.rest_deps import RegistryDep, require_admin
from soar_service.rest_models import MapInfoModel, ReloadResponseModel, UnloadResponseModel
from soar_service.routers.responses import ERROR_RESPONSES

router = APIRouter(
    prefix="/v1/admin/maps/{map_id}",
    tags=["admin"],
    dependencies=[Depends(require_admin)],
    responses=ERROR_RESPONSES,
)


@router.post("/load", response_model=MapInfoModel, summary="Load (and optionally pin) a map version")
async def load(map_id: str, registry: RegistryDep, version: str | None = None) -> dict[str, Any]:
    return await asyncio.to_thread(registry.load, map_id, version)


@router.post("/unload", response_model=UnloadResponseModel, summary="Drop a map from memory")
async def unload(map_id: str, registry: RegistryDep) -> dict[str, Any]:
    return {"was_loaded": await asyncio.to_thread(registry.unload, map_id)}


@router.post("/reload", response_model=ReloadResponseModel, summary="Swap to the newest valid version")
async def reload(map_id: str, registry: RegistryDep) -> dict[str, Any]:
    info, swapped, message = await asyncio.to_thread(registry.reload, map_id)
    return {"map": info, "swapped": swapped, "message": message}
