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
    """How well each place of the map localizes, and where to take more photos.

    Per place: its images, walks, features per image, and how often its own photos, held out
    one at a time, localize back to it, with the places they are confused with; `flags` names
    the places that need more photos. It localizes up to 300 photos, so it takes a compute slot
    as a phone's photo does: 503 with `Retry-After` when the queue is full, 409 before the
    building is trained."""
    # One thread whatever the gate allows, which leaves a core to the phones (bench/coverage_contention.py).
    with gate.admit(timed=False):
        return coverage.coverage_report(session, settings, registry, building_id, per_place, workers=1)
