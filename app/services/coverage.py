"""The coverage report of a trained building (``GET /v1/buildings/{id}/coverage``, ``wayfinder coverage``).

The computation is ``app.vision.coverage.place_coverage`` over the building's serving
index; this module finds the index (the registry in the server, the stored record in the
CLI's local mode), the graph (adjacency, and the places with no image yet) and the localizer
settings. Raises ``NotFound`` for an unknown building and ``NotTrained`` (409) before training.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.errors import InvalidInput, NotTrained
from app.models import Image
from app.services.buildings import get_building
from app.services.localization import adjacency, load_graph, localizer_config
from app.services.serving import IndexRegistry, ServingIndex, load_serving_index
from app.vision.coverage import CoverageConfig, place_coverage

__all__ = ["MAX_PER_PLACE", "coverage_report", "coverage_report_local"]

MAX_PER_PLACE = 50


def _config(settings: Settings, per_place: int | None, workers: int | None = None) -> CoverageConfig:
    if per_place is not None and not 1 <= per_place <= MAX_PER_PLACE:
        raise InvalidInput(f"per_place must be between 1 and {MAX_PER_PLACE}, got {per_place}")
    base = CoverageConfig(workers=workers or settings.cpu_workers)
    if per_place is None:
        return base
    return CoverageConfig(
        **{
            **base.to_dict(),
            "per_place": per_place,
            "max_samples": max(base.max_samples, per_place),
            "tests": base.tests,
        }
    )


def _report(
    session: Session,
    settings: Settings,
    building_id: int,
    serving: ServingIndex,
    per_place: int | None,
    workers: int | None = None,
) -> dict[str, Any]:
    graph = load_graph(session, building_id)
    report = place_coverage(
        serving.map_index,
        adjacency(graph),
        localizer_config(settings),
        _config(settings, per_place, workers),
        all_tags=graph.tags,
    )
    return {"building_id": building_id, "index_version": serving.version, **report.to_dict()}


def coverage_report(
    session: Session,
    settings: Settings,
    registry: IndexRegistry,
    building_id: int,
    per_place: int | None = None,
    workers: int | None = None,
) -> dict[str, Any]:
    """The report for the building's serving index (server side), on ``workers`` threads
    (default ``settings.cpu_workers``). Images deleted since it was trained still match
    from memory until the next training; the report leaves them out, as the CLI's report
    and a restarted server do, so it counts what is mapped."""
    get_building(session, building_id)
    serving = registry.get(building_id)
    present = set(session.scalars(select(Image.id).where(Image.building_id == building_id)))
    if any(int(image_id) not in present for image_id in serving.map_index.image_ids):
        serving = load_serving_index(session, building_id, serving.index_id)
    return _report(session, settings, building_id, serving, per_place, workers)


def coverage_report_local(
    session_factory: sessionmaker[Session], settings: Settings, building_id: int, per_place: int | None = None
) -> dict[str, Any]:
    """The report for the stored index, loaded from the database (the CLI's local mode)."""
    with session_factory() as session:
        building = get_building(session, building_id)
        if building.serving_index_id is None:
            raise NotTrained(f"building {building_id} has no trained index yet; run `wayfinder train`")
        serving = load_serving_index(session, building_id, building.serving_index_id)
        return _report(session, settings, building_id, serving, per_place)
