"""The mapper's coverage report: where the map needs more photos."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query

from app.api.params import INVALID_REQUEST, BuildingId
from app.deps import AdminDep, GateDep, RegistryDep, SessionDep, SettingsDep
from app.schemas.common import ErrorBody
from app.services import coverage

router = APIRouter(
    prefix="/v1/buildings/{building_id}",
    tags=["buildings"],
    responses={401: {"model": ErrorBody}, 404: {"model": ErrorBody}, **INVALID_REQUEST},
)


@router.get("/coverage", responses={409: {"model": ErrorBody}, 422: {"model": ErrorBody}, 503: {"model": ErrorBody}})
def get_coverage(
    building_id: BuildingId,
    _: AdminDep,
    gate: GateDep,
    session: SessionDep,
    settings: SettingsDep,
    registry: RegistryDep,
    per_place: Annotated[
        int | None, Query(ge=1, le=coverage.MAX_PER_PLACE, description="images asked per place (default 20)")
    ] = None,
) -> dict[str, Any]:
    """Per place: images, walks, features per image and leave-one-out self-localization, with
    the places it is confused with; ``flags`` says where to take more photos.

    Up to 300 localizations: it takes a compute slot as a photo does (503 with Retry-After
    when the queue is full), and one thread whatever the gate allows, which leaves a core to
    the phones. On ie-tower-dev a report took as long alone on one thread as on two, and a
    phone's p50 beside it was 91-102 ms, against 135-137 ms when it ran outside the gate on
    two (``bench/coverage_contention.py``; README, "Operating Wayfinder")."""
    with gate.admit(timed=False):
        return coverage.coverage_report(session, settings, registry, building_id, per_place, workers=1)
