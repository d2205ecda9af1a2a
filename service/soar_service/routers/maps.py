"""GET /v1/maps and /v1/maps/{map_id}: what is in the store, and what a client needs to prepare scans."""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter

from soar_service.rest_deps import RegistryDep
from soar_service.rest_models import MapInfoModel, MapListModel
from soar_service.routers.responses import ERROR_RESPONSES

router = APIRouter(prefix="/v1/maps", tags=["maps"])


@router.get("", response_model=MapListModel, summary="Every map in the store, loaded or not")
async def list_maps(registry: RegistryDep) -> dict[str, Any]:
    return {"maps": await asyncio.to_thread(registry.infos)}


@router.get(
    "/{map_id}",
    response_model=MapInfoModel,
    responses=ERROR_RESPONSES,
    summary="One map: what a client needs to prepare scans",
)
async def get_map(map_id: str, registry: RegistryDep) -> dict[str, Any]:
    return await asyncio.to_thread(registry.info, map_id)
