from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

__all__ = ["PublicBuildingOut", "PublicBuildingList", "PublicPlaceOut", "PlaceList"]


class PublicBuildingOut(BaseModel):
    id: int = Field(description="the building's id, for the other routes and the phone page's link (/app/?building=ID)")
    name: str = Field(description="the building's name")
    state: Literal["none", "ready", "unavailable"] = Field(
        description="ready: localize answers; none: not mapped yet; unavailable: its index failed to load"
    )


class PublicBuildingList(BaseModel):
    buildings: list[PublicBuildingOut] = Field(description="every building on this server, by name")


class PublicPlaceOut(BaseModel):
    tag: str = Field(description="the place's identifier: give it as a destination or a journey's start")
    name: str = Field(description="the place's name, to show and to speak")
    floor: int | None = Field(default=None, description="its floor (negative below ground), or null")


class PlaceList(BaseModel):
    building: PublicBuildingOut = Field(description="the building these places belong to")
    places: list[PublicPlaceOut] = Field(description="every place of the building's graph, by floor and then name")
