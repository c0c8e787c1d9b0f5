"""What the phone page may know before it asks anything: which buildings this server
maps (names and whether they answer yet) and the places of one, for a destination search.

Open like ``localize``: nothing here is more than a visitor reads on the building's signs,
so it carries no counts, versions or image details (those are the mapper's, behind the
admin token).
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy.orm import Session

from app.models import Building
from app.services import buildings, graph
from app.services.serving import IndexRegistry

__all__ = ["PublicBuilding", "PublicPlace", "public_buildings", "public_building", "building_places"]


@dataclass(frozen=True, slots=True)
class PublicBuilding:
    id: int
    name: str
    #: ``none`` (not trained: localize answers 409), ``ready`` or ``unavailable``.
    state: str


@dataclass(frozen=True, slots=True)
class PublicPlace:
    tag: str
    name: str
    floor: int | None


def _public(building: Building, registry: IndexRegistry) -> PublicBuilding:
    return PublicBuilding(id=building.id, name=building.name, state=buildings.index_state(building, registry)["state"])


def public_buildings(session: Session, registry: IndexRegistry) -> list[PublicBuilding]:
    """Every building, by name."""
    listed = [_public(b, registry) for b in buildings.list_buildings(session)]
    return sorted(listed, key=lambda b: (b.name.casefold(), b.id))


def public_building(session: Session, registry: IndexRegistry, building_id: int) -> PublicBuilding:
    """One building; ``NotFound`` when there is none with this id."""
    return _public(buildings.get_building(session, building_id), registry)


def building_places(session: Session, building_id: int) -> list[PublicPlace]:
    """The building's places, by floor and then name; ``NotFound`` for an unknown building."""
    buildings.get_building(session, building_id)
    nodes, _ = graph.get_graph(session, building_id)
    places = [PublicPlace(tag=n.tag, name=n.name, floor=n.floor) for n in nodes]
    return sorted(places, key=lambda p: (p.floor is None, p.floor or 0, p.name.casefold(), p.tag))
