"""Buildings: create, list, describe (counts and index state), delete."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.errors import Conflict, InvalidInput, NotFound
from app.models import Building, Image, Node
from app.serving import IndexRegistry

__all__ = ["BuildingInfo", "create_building", "get_building", "find_building", "list_buildings",
           "describe", "delete_building", "index_state"]


@dataclass
class BuildingInfo:
    building: Building
    image_count: int
    node_count: int
    index: dict[str, Any]


def create_building(session: Session, name: str) -> Building:
    name = name.strip()
    if not name:
        raise InvalidInput("building name must not be empty")
    if session.scalar(select(Building.id).where(Building.name == name)) is not None:
        raise Conflict(f"a building named {name!r} already exists")
    building = Building(name=name)
    session.add(building)
    try:
        session.flush()
    except IntegrityError as exc:  # a concurrent create with the same name
        raise Conflict(f"a building named {name!r} already exists") from exc
    return building


def get_building(session: Session, building_id: int) -> Building:
    building = session.get(Building, building_id)
    if building is None:
        raise NotFound(f"building {building_id} does not exist")
    return building


def find_building(session: Session, name: str) -> Building | None:
    return session.scalar(select(Building).where(Building.name == name))


def list_buildings(session: Session) -> list[Building]:
    return list(session.scalars(select(Building).order_by(Building.id)))


def index_state(building: Building, registry: IndexRegistry) -> dict[str, Any]:
    """``{"state": "none"|"ready"|"unavailable", "version", "trained_at", ...}``."""
    state: dict[str, Any] = {
        "state": "none", "version": None, "trained_at": None,
        "vocabulary_size": None, "n_images": None, "reason": None,
    }
    serving, reason = registry.peek(building.id)
    if serving is not None:
        state.update(
            state="ready",
            version=serving.version,
            trained_at=serving.trained_at,
            vocabulary_size=int(serving.map_index.quantizer.size),
            n_images=serving.map_index.size,
        )
        if building.serving_index_id not in (None, serving.index_id):
            state["reason"] = (f"a newer index (id {building.serving_index_id}) was stored by another process; "
                               "restart the server to serve it")
    elif reason is not None:
        state.update(state="unavailable", reason=reason)
    elif building.serving_index_id is not None:
        state.update(state="unavailable", reason="the stored index is not loaded; restart the server")
    return state


def describe(session: Session, building: Building, registry: IndexRegistry) -> BuildingInfo:
    image_count = session.scalar(select(func.count(Image.id)).where(Image.building_id == building.id)) or 0
    node_count = session.scalar(select(func.count(Node.id)).where(Node.building_id == building.id)) or 0
    return BuildingInfo(building, int(image_count), int(node_count), index_state(building, registry))


def delete_building(session: Session, building_id: int) -> None:
    """Delete the building and everything in it. Images go first: their node link is RESTRICT."""
    building = get_building(session, building_id)
    building.serving_index_id = None
    session.flush()
    session.execute(delete(Image).where(Image.building_id == building_id))
    session.delete(building)
    session.flush()
