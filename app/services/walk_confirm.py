"""Confirming a walk's proposal: the mapper's decisions store its key frames as images.

``confirm_walk`` claims the proposed walk, checks every decision, changes the graph (new
places, confirmed edges, coordinates) in one replacement and stores the chosen key frames
through ``services.images.ingest``, all in the caller's transaction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import rowcount
from app.errors import Conflict, InvalidInput
from app.models import Building, Walk, WalkKeyframe
from app.services import graph as graph_service
from app.services import images
from app.services.buildings import hold_building
from app.services.walks import get_walk

__all__ = ["Decision", "NewPlaceSpec", "ConnectSpec", "EdgeDecision", "PlaceXY", "confirm_walk"]


@dataclass(frozen=True)
class ConnectSpec:
    tag: str
    steps: int
    via: str = "walk"


@dataclass(frozen=True)
class NewPlaceSpec:
    tag: str
    name: str
    floor: int | None = None
    connect_to: tuple[ConnectSpec, ...] = ()


@dataclass(frozen=True)
class EdgeDecision:
    """A confirmed edge (bidirectional) between two places: existing or new in this walk."""

    from_tag: str
    to_tag: str
    steps: int
    via: str = "walk"


@dataclass(frozen=True)
class PlaceXY:
    """Confirmed coordinates of a place (the graph's planar x east, y north)."""

    tag: str
    x: float
    y: float


@dataclass(frozen=True)
class Decision:
    """What to do with proposed segment ``index``: exactly one of the three."""

    index: int
    tag: str | None = None
    new_place: NewPlaceSpec | None = None
    skip: bool = False


def confirm_walk(
    session: Session,
    settings: Settings,
    building_id: int,
    walk_id: int,
    decisions: list[Decision],
    edges: Sequence[EdgeDecision] = (),
    layout: Sequence[PlaceXY] = (),
) -> Walk:
    """Store the confirmed segments of a proposal in the caller's transaction.

    Segments not listed are skipped. New places, the confirmed ``edges`` (an edge
    between two places already joined on foot replaces its steps) and ``layout`` (x/y
    of existing or new places) change the graph in one replacement (validated as ``PUT
    /graph`` validates, the graph's version counts up) before the key frames are stored.
    Raises ``Conflict`` (the walk is not awaiting confirmation), ``InvalidInput`` /
    ``InvalidGraph`` (422: bad index, unknown or taken tag, bad edge or coordinates).
    """
    walk = _claim(session, building_id, walk_id)
    assert walk.proposal is not None  # _claim refuses a walk without a proposal
    proposed = walk.proposal["segments"]
    _check_indices(proposed, decisions)
    new_places, tags = _check_places(session, building_id, decisions)
    _check_edges_and_layout(building_id, tags, edges, layout)
    graph_report: dict[str, Any] = {"edges": [], "layout": []}
    if new_places or edges or layout:
        graph_report = _change_graph(session, building_id, new_places, edges, layout)

    # Not skipped: exactly one of tag and new_place is set (Decision), which mypy cannot see.
    tag_for = {d.index: (d.tag or d.new_place.tag) for d in decisions if not d.skip}  # type: ignore[union-attr]
    results, by_segment = _store_keyframes(session, settings, building_id, walk, tag_for)
    walk.result = {
        "walk_id": walk_id,
        "mode": "propose",
        "confirmed": True,
        "stored": sum(not r.duplicate for r in results),
        "duplicates": sum(r.duplicate for r in results),
        "image_ids": [r.image.id for r in results],
        "created_places": [p.tag for p in new_places],
        "segments": _segment_report(proposed, decisions, tag_for, by_segment),
        **graph_report,
    }
    walk.state = "stored"
    session.execute(delete(WalkKeyframe).where(WalkKeyframe.walk_id == walk_id))
    session.flush()
    return walk


def _claim(session: Session, building_id: int, walk_id: int) -> Walk:
    """The proposed walk, marked stored so no other confirm takes it; ``Conflict`` if it is not proposed."""
    # Claimed first, by the transaction's first statement (a write: it waits for any other
    # writer rather than reading a snapshot that one could change): of two confirms at once,
    # the second finds the walk stored and gets 409, where it used to store the same places
    # again and fail on their unique tags with a 500. An error later rolls the claim back.
    claimed = rowcount(
        session,
        update(Walk)
        .where(Walk.id == walk_id, Walk.building_id == building_id, Walk.state == "proposed")
        .values(state="stored"),
    )
    walk = get_walk(session, building_id, walk_id)
    if claimed != 1 or not walk.proposal:
        raise Conflict(f"walk {walk_id} is {walk.state}, not awaiting confirmation")
    return walk


def _check_indices(proposed: list[dict[str, Any]], decisions: list[Decision]) -> None:
    """Every decision names a proposed segment, and none twice."""
    seen: set[int] = set()
    for i, decision in enumerate(decisions):
        if not 0 <= decision.index < len(proposed):
            raise InvalidInput(
                f"segments[{i}].index {decision.index} is not a proposed segment (0..{len(proposed) - 1})"
            )
        if decision.index in seen:
            raise InvalidInput(f"segments[{i}]: segment {decision.index} is listed twice")
        seen.add(decision.index)


def _check_places(session: Session, building_id: int, decisions: list[Decision]) -> tuple[list[NewPlaceSpec], set[str]]:
    """The decisions' new places (untaken tags, each once) and the tags the walk may name: existing and new."""
    existing = set(graph_service.nodes_by_tag(session, building_id))
    new_places = [d.new_place for d in decisions if d.new_place is not None]
    new_tags: set[str] = set()
    for place in new_places:
        if place.tag in existing:
            raise InvalidInput(
                f"new place {place.tag!r} is already a node of building {building_id}; "
                'confirm the segment with "tag" instead',
                extra={"tag": place.tag},
            )
        if place.tag in new_tags:
            raise InvalidInput(f"new place {place.tag!r} is given twice", extra={"tag": place.tag})
        new_tags.add(place.tag)
    for i, decision in enumerate(decisions):
        if decision.tag is not None and decision.tag not in existing | new_tags:
            raise InvalidInput(
                f"segments[{i}].tag {decision.tag!r} is not a node of building {building_id}",
                extra={"tag": decision.tag},
            )
    return new_places, existing | new_tags


def _store_keyframes(
    session: Session, settings: Settings, building_id: int, walk: Walk, tag_for: dict[int, str]
) -> tuple[list[images.IngestResult], dict[int, dict[str, Any]]]:
    """The key frames of the confirmed segments as images; the results, and their counts by segment."""
    keyframes = list(
        session.scalars(select(WalkKeyframe).where(WalkKeyframe.walk_id == walk.id).order_by(WalkKeyframe.position))
    )
    chosen = [k for k in keyframes if k.segment in tag_for]
    items = [images.IngestItem(k.filename, k.content, tag_for[k.segment], walk.name, k.frame) for k in chosen]
    results = images.ingest(session, settings, building_id, items) if items else []
    by_segment: dict[int, dict[str, Any]] = {}
    for kept, result in zip(chosen, results, strict=True):
        entry = by_segment.setdefault(kept.segment, {"stored": 0, "duplicates": 0, "image_ids": []})
        entry["duplicates" if result.duplicate else "stored"] += 1
        entry["image_ids"].append(result.image.id)
    return results, by_segment


def _segment_report(
    proposed: list[dict[str, Any]],
    decisions: list[Decision],
    tag_for: dict[int, str],
    by_segment: dict[int, dict[str, Any]],
) -> list[dict[str, Any]]:
    """What became of each proposed segment: its action, tag and stored images."""
    decided = {d.index: d for d in decisions}
    report_segments = []
    for segment in proposed:
        choice = decided.get(segment["index"])
        action = "skip" if choice is None or choice.skip else "new_place" if choice.new_place else "tag"
        report_segments.append(
            {
                "index": segment["index"],
                "action": action,
                "tag": tag_for.get(segment["index"]),
                "frames": segment["frames"],
                **by_segment.get(segment["index"], {"stored": 0, "duplicates": 0, "image_ids": []}),
            }
        )
    return report_segments


def _check_edges_and_layout(
    building_id: int, tags: set[str], edges: Sequence[EdgeDecision], layout: Sequence[PlaceXY]
) -> None:
    """Every edge's ends and every placed tag are places of the building or of this walk; none placed twice."""
    for i, edge in enumerate(edges):
        for end in (edge.from_tag, edge.to_tag):
            if end not in tags:
                raise InvalidInput(
                    f"edges[{i}]: {end!r} is not a node of building {building_id} nor a new place of this walk",
                    extra={"tag": end},
                )
    seen: set[str] = set()
    for i, point in enumerate(layout):
        if point.tag not in tags:
            raise InvalidInput(
                f"layout[{i}].tag {point.tag!r} is not a node of building {building_id} nor a new place of this walk",
                extra={"tag": point.tag},
            )
        if point.tag in seen:
            raise InvalidInput(f"layout[{i}]: {point.tag!r} is placed twice", extra={"tag": point.tag})
        seen.add(point.tag)


def _change_graph(
    session: Session,
    building_id: int,
    new_places: list[NewPlaceSpec],
    edges: Sequence[EdgeDecision],
    layout: Sequence[PlaceXY],
) -> dict[str, Any]:
    """New places, confirmed edges and coordinates in one graph replacement; what changed."""
    # The building's row first: the graph read next is the one this replacement follows.
    hold_building(session, building_id, graph_version=Building.graph_version)
    current_nodes, current_edges = graph_service.get_graph(session, building_id)
    xy = {p.tag: (p.x, p.y) for p in layout}
    nodes = [graph_service.NodeSpec(n.tag, n.name, n.floor, *xy.get(n.tag, (n.x, n.y))) for n in current_nodes]
    nodes += [graph_service.NodeSpec(p.tag, p.name, p.floor, *xy.get(p.tag, (None, None))) for p in new_places]
    specs = [graph_service.EdgeSpec(a, b, e.steps, e.via, e.bidirectional) for e, a, b in current_edges]
    specs += [graph_service.EdgeSpec(p.tag, c.tag, c.steps, c.via) for p in new_places for c in p.connect_to]
    report = []
    for edge in edges:
        pair = {edge.from_tag, edge.to_tag}
        same = [i for i, e in enumerate(specs) if {e.from_tag, e.to_tag} == pair and e.via == edge.via]
        if same:
            for i in same:
                specs[i] = replace(specs[i], steps=edge.steps)
        else:
            specs.append(graph_service.EdgeSpec(edge.from_tag, edge.to_tag, edge.steps, edge.via))
        report.append(
            {"from": edge.from_tag, "to": edge.to_tag, "steps": edge.steps, "action": "updated" if same else "added"}
        )
    graph_service.replace_graph(session, building_id, nodes, specs)
    return {"edges": report, "layout": [{"tag": p.tag, "x": p.x, "y": p.y} for p in layout]}
