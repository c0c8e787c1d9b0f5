"""The mapper's coverage report: where the map needs more photos."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query

from app.api.params import INVALID_REQUEST, BuildingId
from app.deps import AdminDep, RegistryDep, SessionDep, SettingsDep
from app.schemas.common import ErrorBody
from app.services import coverage

router = APIRouter(prefix="/v1/buildings/{building_id}", tags=["buildings"],
                   responses={401: {"model": ErrorBody}, 404: {"model": ErrorBody}, **INVALID_REQUEST})


@router.get("/coverage", responses={409: {"model": ErrorBody}, 422: {"model": ErrorBody}})
def get_coverage(
    building_id: BuildingId,
    _: AdminDep,
    session: SessionDep,
    settings: SettingsDep,
    registry: RegistryDep,
    per_place: Annotated[int | None, Query(ge=1, le=coverage.MAX_PER_PLACE,
                                           description="images asked per place (default 20)")] = None,
) -> dict[str, Any]:
    """Per place: images, walks, features per image and leave-one-out self-localization, with
    the places it is confused with; ``flags`` says where to take more photos."""
    return coverage.coverage_report(session, settings, registry, building_id, per_place)
