"""The phone page's directory: the buildings and their places, open like ``localize``."""

from __future__ import annotations

from dataclasses import asdict

from fastapi import APIRouter

from app.api.params import INVALID_REQUEST, BuildingId
from app.deps import ClientDep, RegistryDep, SessionDep
from app.schemas.common import ErrorBody
from app.schemas.directory import PlaceList, PublicBuildingList, PublicBuildingOut, PublicPlaceOut
from app.services import directory

router = APIRouter(tags=["localization"], responses={401: {"model": ErrorBody}, **INVALID_REQUEST})


@router.get("/v1/directory", response_model=PublicBuildingList)
def list_public_buildings(_: ClientDep, session: SessionDep, registry: RegistryDep) -> PublicBuildingList:
    """The buildings this server maps, with their names and whether they answer yet: for a
    phone app to pick one. Open like `localize` (the client token when one is set)."""
    return PublicBuildingList(
        buildings=[PublicBuildingOut(**asdict(b)) for b in directory.public_buildings(session, registry)]
    )


@router.get("/v1/buildings/{building_id}/places", response_model=PlaceList, responses={404: {"model": ErrorBody}})
def list_places(building_id: BuildingId, _: ClientDep, session: SessionDep, registry: RegistryDep) -> PlaceList:
    """The building's places (tag, name, floor), for a destination search. Open like `localize`."""
    return PlaceList(
        building=PublicBuildingOut(**asdict(directory.public_building(session, registry, building_id))),
        places=[PublicPlaceOut(**asdict(p)) for p in directory.building_places(session, building_id)],
    )
