"""Journeys: following one user through a building with the filter of ``app.navigation.journey``.

A journey keeps a belief over the building's places (and "somewhere unmapped"), which
each observation updates in this order: the steps walked, the floors ridden
(``floor_change``; with steps, one move, ``predict_floor_change``), the floor said, the
photos, and last the place confirmed (``at``).
No photo is stored, only the belief, the counts and the last answer. A journey lives
``WAYFINDER_JOURNEY_TTL_S`` from its start, then is deleted: at each new journey and
by ``delete_expired`` (an expired one is answered 404 meanwhile).

A photo's evidence is the answer of ``localization.localize`` turned into a likelihood
over the states (``photo_likelihood``, ``app.navigation.journey.photo_likelihood``: a
ratio from its confidence, shared with the answer's look-alikes on other floors; a photo
found nowhere still points at its best candidate, with that ratio to the power 0.75; the
places the graph test's vote kept or rejected gain a little, decision 0043); a
photo with a quality problem that found nothing says nothing. The answer keeps
``evidence.photos_here``, how many photos the user has sent from where they stand (no steps
or floor change since), which the next observation reads back: the photos of one standstill
may count less and less (``JourneyConfig.standstill_decay``; measured, they count in full).
The journey says ``localized`` only from ``JourneyConfig.localized_at`` (docs/decisions/0039).

Two observations of one journey at once: each reads the journey's ``version`` and
writes only if it is unchanged (``UPDATE ... WHERE version = :read``); the later one gets
``Conflict`` (409) and may send its observation again.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
from sqlalchemy import delete, update
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import rowcount
from app.errors import Conflict, InvalidInput, NotFound, UnknownDestination
from app.models import Journey, utcnow
from app.navigation import journey as belief_filter
from app.navigation.graph import BuildingGraph
from app.navigation.journey import DEFAULT_CONFIG, UNMAPPED, JourneyConfig, PlaceSpace
from app.navigation.routing import resolve_place, shortest_route
from app.services import localization
from app.services.buildings import get_building
from app.services.serving import IndexRegistry

__all__ = [
    "Observation",
    "create_journey",
    "observe_journey",
    "journey_state",
    "delete_journey",
    "delete_expired",
    "photo_likelihood",
]

#: A floor holding less than this share of the belief's places leaves the floor in doubt.
FLOOR_SURE = 0.8
#: The places a journey's answer lists.
CANDIDATES = 5

ASK_FLOOR = "Which floor are you on?"
TURN_LEFT = "Take another photo, turned a little to your left."
OFF_MAP = "This place does not seem to be on the map. Go back to the last place you knew, or say where you are."


@dataclass(frozen=True, slots=True)
class Observation:
    """What the phone sends: any of these, at least one. ``images`` as in localize, current first."""

    images: tuple[tuple[str, bytes], ...] = ()
    steps: int | None = None
    heading: float | None = None
    floor_change: int | None = None
    floor: int | None = None
    at: str | None = None

    @property
    def empty(self) -> bool:
        return not self.images and all(
            value is None for value in (self.steps, self.heading, self.floor_change, self.floor, self.at)
        )


def _new_id() -> str:
    # 24 random bytes: 192 bits, far past guessing; never a serial.
    return secrets.token_urlsafe(24)


def delete_expired(session: Session) -> int:
    """Delete every journey past its ``expires_at``; returns how many."""
    return rowcount(
        session, delete(Journey).where(Journey.expires_at < utcnow()).execution_options(synchronize_session=False)
    )


def _journey(session: Session, building_id: int, journey_id: str) -> Journey:
    """The live journey; ``NotFound`` for an unknown, expired or other building's id. An
    expired one is not deleted here: a 404 rolls its request back (``delete_expired`` does it)."""
    found = session.get(Journey, journey_id)
    if found is None or found.building_id != building_id or found.expires_at < utcnow():
        raise NotFound(f"journey {journey_id!r} does not exist in building {building_id} (or it has expired)")
    return found


def _space(session: Session, graphs: localization.GraphCache, building_id: int) -> PlaceSpace:
    """The states of the building's current graph, kept by ``graphs`` until the graph changes:
    building them each observation cost it more than the filter's arithmetic."""
    space = graphs.space(session, get_building(session, building_id))
    if not len(space.graph):
        raise Conflict(f"building {building_id} has no places yet; put its graph first")
    return space


def _resolve(graph: BuildingGraph, field: str, query: str) -> str:
    """The one place ``query`` names; a 422 that names ``field`` otherwise (a destination's
    is ``unknown_destination``, a start's or a confirmed place's ``unknown_place``)."""
    try:
        return resolve_place(graph, query, role=field)
    except UnknownDestination as exc:  # the resolver names every role but the destination
        raise UnknownDestination(f"{field}: {exc.detail}", extra=exc.extra) from exc


def _check_floor_change(graph: BuildingGraph, delta: int) -> None:
    floors = localization.known_floors(graph)
    span = floors[-1] - floors[0] if floors else 0
    if abs(delta) > span:
        raise InvalidInput(f"floor_change: {delta} is more floors than the building spans ({span})")


def photo_likelihood(
    space: PlaceSpace,
    answer: dict[str, Any],
    config: JourneyConfig = DEFAULT_CONFIG,
    weight: float = 1.0,
    look_alikes: Sequence[np.ndarray] | None = None,
) -> np.ndarray | None:
    """(n_places + 1,) float64: the likelihood of a localize ``answer`` at each state
    (``journey.photo_likelihood``, raised to ``weight``, with ``look_alikes`` when given), or
    None when the photo says nothing (a photo with a quality problem that found no place)."""
    tag = answer.get("tag")
    photo = answer.get("photo") or {}
    if (tag is None or tag not in space.index) and photo.get("problems"):
        return None
    confidence = float(answer.get("confidence") or 0.0)
    ranked = [c["tag"] for c in answer.get("candidates") or [] if c.get("tag")]
    status = str(answer.get("status"))
    best = ranked[0] if ranked else None
    vote = (answer.get("tests") or {}).get("graph") or {}
    return belief_filter.photo_likelihood(
        space,
        status,
        tag,
        confidence,
        config,
        weight,
        best,
        look_alikes,
        kept=vote.get("kept_tags") or (),
        rejected=vote.get("rejected_tags") or (),
    )


def _probe_confusions(registry: IndexRegistry, building_id: int) -> Mapping[str, Mapping[str, int]] | None:
    """The serving index's walk-probe confusions (``calibration.probe_confusions``), if any."""
    serving, _ = registry.peek(building_id)
    if serving is None:
        return None
    confusions = serving.map_index.calibration.get("probe_confusions")
    return confusions if isinstance(confusions, dict) else None


def _place(graph: BuildingGraph, tag: str) -> dict[str, Any]:
    place = graph.place(tag)
    return {"tag": tag, "name": place.name, "floor": place.floor}


def _candidates(space: PlaceSpace, belief: np.ndarray) -> list[dict[str, Any]]:
    ranked = belief_filter.ranked(space, belief, CANDIDATES + 1)
    # A place the belief rules out (another floor than the one said) is no candidate.
    places = [c for c in ranked if c.tag != UNMAPPED and round(c.probability, 4) > 0][:CANDIDATES]
    return [
        {"tag": c.tag, "name": space.graph.place(c.tag).name, "probability": round(c.probability, 4)} for c in places
    ]


def _floor_in_doubt(space: PlaceSpace, belief: np.ndarray) -> bool:
    """True when the belief's places are split between floors, none holding ``FLOOR_SURE``."""
    on_places = belief[: space.unmapped]
    known = ~np.isnan(space.floors)
    total = float(on_places[known].sum())
    if total <= 0.0:
        return False
    shares = [float(on_places[space.floors == f].sum()) / total for f in np.unique(space.floors[known])]
    return len(shares) > 1 and max(shares) < FLOOR_SURE


def _summary(
    settings: Settings, space: PlaceSpace, belief: np.ndarray, photo_advice: str | None, config: JourneyConfig
) -> tuple[str, str | None, float, str | None]:
    """(status, tag or None, confidence, advice) of a belief."""
    top = belief_filter.ranked(space, belief, 1)[0]
    if top.tag == UNMAPPED:
        return "not_found", None, 0.0, photo_advice or OFF_MAP
    # The single photo's floor for "not found"; "localized" asks more of a belief (0039).
    thresholds = localization.localizer_config(settings).status
    if top.probability >= config.localized_at:
        return "localized", top.tag, top.probability, None
    status = "uncertain" if top.probability >= thresholds.not_found_confidence else "not_found"
    if _floor_in_doubt(space, belief):
        advice = ASK_FLOOR
    else:
        advice = photo_advice or TURN_LEFT
    return status, (top.tag if status == "uncertain" else None), top.probability, advice


def _route_from(graph: BuildingGraph, source: str, target: str) -> dict[str, Any] | None:
    try:
        return localization.route_body(graph, shortest_route(graph, source, target))
    except InvalidInput:  # not connected: there is no route to give
        return None


def _answer(
    settings: Settings,
    space: PlaceSpace,
    row: Journey,
    belief: np.ndarray,
    photo_answer: dict[str, Any] | None,
    evidence: dict[str, Any],
    config: JourneyConfig,
) -> dict[str, Any]:
    """The journey's answer for ``belief``; updates ``row``'s route and state to match."""
    graph = space.graph
    status, tag, confidence, advice = _summary(
        settings, space, belief, photo_answer.get("advice") if photo_answer else None, config
    )
    route: dict[str, Any] | None = None
    off_route = rerouted = arrived = False
    next_instruction: str | None = None
    if row.destination is not None and row.destination in graph and status == "localized" and tag is not None:
        arrived = tag == row.destination
        route = _route_from(graph, tag, row.destination)
        planned = row.route or []
        off_route = bool(planned) and tag not in planned
        if route is not None:
            if off_route:
                rerouted = True
            # The planned route is kept from the place it was planned at, or re-planned from here.
            if off_route or not planned:
                row.route = [route["from"], *(leg["to"] for leg in route["legs"])]
            next_instruction = route["instructions"][0] if route["instructions"] else None
        else:
            next_instruction = f"There is no way from here to {graph.place(row.destination).name} on the map."
    if arrived and tag is not None:
        row.state = "arrived"
        next_instruction = f"You have arrived at {graph.place(tag).name}."
    return {
        "id": row.id,
        "state": row.state,
        "status": status,
        **(_place(graph, tag) if tag is not None else {"tag": None, "name": None, "floor": None}),
        "confidence": round(confidence, 4),
        "candidates": _candidates(space, belief),
        "unmapped": round(float(belief[space.unmapped]), 4),
        "evidence": evidence,
        "photo": photo_answer.get("photo") if photo_answer else None,
        "advice": advice,
        "route": route,
        "next_instruction": next_instruction,
        "off_route": off_route,
        "rerouted": rerouted,
        "arrived": arrived,
        "destination": row.destination,
        "observations": row.observations,
        "expires_at": row.expires_at.isoformat(),
    }


def create_journey(
    session: Session,
    settings: Settings,
    graphs: localization.GraphCache,
    building_id: int,
    destination: str | None = None,
    start: str | None = None,
    floor: int | None = None,
    config: JourneyConfig = DEFAULT_CONFIG,
) -> dict[str, Any]:
    """Start a journey; ``destination`` and ``start`` are tags or place names. ``config``:
    the filter's constants (the evaluation's sweeps try others)."""
    delete_expired(session)
    space = _space(session, graphs, building_id)
    graph = space.graph
    target = _resolve(graph, "destination", destination) if destination is not None else None
    if start is not None:
        belief = belief_filter.at_place(space, _resolve(graph, "start", start))
    else:
        belief = belief_filter.uniform(space, config)
    if floor is not None:
        localization.check_floor(graph, floor)
        belief = belief_filter.observe_floor(space, belief, floor, config)
    now = utcnow()
    row = Journey(
        id=_new_id(),
        building_id=building_id,
        state="active",
        destination=target,
        belief={},
        observations=0,
        photos=0,
        steps=0,
        version=0,
        created_at=now,
        updated_at=now,
        expires_at=now + timedelta(seconds=settings.journey_ttl_s),
    )
    evidence = {"motion": None, "photo": None, "at": start is not None, "photos_here": 0}
    body = _answer(settings, space, row, belief, None, evidence, config)
    row.belief = belief_filter.to_mapping(space, belief)
    row.last_answer = body
    session.add(row)
    session.flush()
    return body


def observe_journey(
    session: Session,
    settings: Settings,
    registry: IndexRegistry,
    graphs: localization.GraphCache,
    building_id: int,
    journey_id: str,
    observation: Observation,
    threads: int | None = None,
    locate: Callable[..., dict[str, Any]] = localization.localize,
    config: JourneyConfig = DEFAULT_CONFIG,
    confusions: Mapping[str, Mapping[str, int]] | None = None,
) -> dict[str, Any]:
    """Update the journey with ``observation`` and answer where the user now is. ``confusions``:
    the map's walk-probe confusions for the photo's look-alikes, the serving index's when None
    (a replay of kept answers has no index). ``threads``:
    how many the photos may compute on (as ``localization.localize``). ``locate``: the photos'
    localize use case, ``localization.localize`` or a caller's cache of its answers (the
    evaluation replays one frame in several journeys). ``config``: the filter's constants."""
    started = time.perf_counter()
    if observation.empty:
        raise InvalidInput("send at least one of images (or image), steps, heading, floor_change, floor or at")
    row = _journey(session, building_id, journey_id)
    # Detached: the ORM's own flush would write without the version check, so the changes
    # are written by one conditional UPDATE at the end.
    session.expunge(row)
    read_version = row.version
    space = _space(session, graphs, building_id)
    graph = space.graph
    # Checked before any photo is computed: a bad value costs no CPU.
    if observation.floor_change is not None:
        _check_floor_change(graph, observation.floor_change)
    if observation.floor is not None:
        localization.check_floor(graph, observation.floor)
    at = _resolve(graph, "at", observation.at) if observation.at is not None else None

    belief, motion = _moved(space, belief_filter.from_mapping(space, row.belief, config), observation, config)
    photos_here = 0 if observation.steps or observation.floor_change else _photos_here(row.last_answer)
    photo_answer: dict[str, Any] | None = None
    photo_evidence: dict[str, Any] | None = None
    timings: dict[str, float] = {}
    if observation.images:
        photo_answer = locate(
            session, settings, registry, building_id, list(observation.images), threads=threads, graphs=graphs
        )
        timings.update(photo_answer["timings_ms"])
        photos_here += 1
        learned = graphs.look_alikes(building_id, space, confusions or _probe_confusions(registry, building_id), config)
        belief, photo_evidence = _seen(space, belief, photo_answer, config, photos_here, learned)
    if at is not None:
        belief = belief_filter.at_place(space, at)

    row.observations += 1
    row.photos += 1 if observation.images else 0
    row.steps += observation.steps or 0
    evidence = {"motion": motion, "photo": photo_evidence, "at": at, "photos_here": photos_here}
    body = _answer(settings, space, row, belief, photo_answer, evidence, config)
    timings["filter"] = (time.perf_counter() - started) * 1000 - timings.get("total", 0.0)
    timings["total"] = (time.perf_counter() - started) * 1000
    body["timings_ms"] = {k: round(v, 2) for k, v in timings.items()}
    _write(session, journey_id, read_version, row, space, belief, body)
    return body


def _photos_here(last_answer: dict[str, Any] | None) -> int:
    """How many photos the previous answer counted at the user's standstill (0 for none)."""
    evidence = (last_answer or {}).get("evidence") or {}
    count = evidence.get("photos_here")
    return count if isinstance(count, int) and count > 0 else 0


def _moved(
    space: PlaceSpace, belief: np.ndarray, observation: Observation, config: JourneyConfig
) -> tuple[np.ndarray, dict[str, Any]]:
    """The belief after the observation's steps, floor change and floor; what the motion said."""
    if observation.floor_change:
        # One move: the steps counted on the stairs are the floor change, not a walk beside it.
        belief = belief_filter.predict_floor_change(
            space, belief, observation.floor_change, observation.steps or 0, config
        )
    elif observation.steps:
        belief = belief_filter.predict_steps(space, belief, observation.steps, config, heading=observation.heading)
    if observation.floor is not None:
        belief = belief_filter.observe_floor(space, belief, observation.floor, config)
    moved = belief_filter.ranked(space, belief, 1)[0]
    motion = {
        "steps": observation.steps,
        "floor_change": observation.floor_change,
        "floor": observation.floor,
        "heading": observation.heading,
        "top": None if moved.tag == UNMAPPED else moved.tag,
        "probability": round(moved.probability, 4),
    }
    return belief, motion


def _seen(
    space: PlaceSpace,
    belief: np.ndarray,
    photo_answer: dict[str, Any],
    config: JourneyConfig,
    photos_here: int,
    look_alikes: Sequence[np.ndarray] | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The belief after a photo's localize answer, the ``photos_here``-th of its standstill;
    what the photo said and did to its place."""
    weight = belief_filter.standstill_weight(photos_here, config)
    likelihood = photo_likelihood(space, photo_answer, config, weight, look_alikes)
    before = float(belief[space.index[photo_answer["tag"]]]) if photo_answer["tag"] in space.index else None
    if likelihood is not None:
        belief = belief_filter.observe(belief, likelihood)
    photo_evidence = {
        "status": photo_answer["status"],
        "tag": photo_answer["tag"],
        "confidence": photo_answer["confidence"],
        "used": likelihood is not None,
        "weight": round(weight, 4),
        "probability_before": None if before is None else round(before, 4),
        "probability_after": None
        if photo_answer["tag"] not in space.index
        else round(float(belief[space.index[photo_answer["tag"]]]), 4),
    }
    return belief, photo_evidence


def _write(
    session: Session,
    journey_id: str,
    read_version: int,
    row: Journey,
    space: PlaceSpace,
    belief: np.ndarray,
    body: dict[str, Any],
) -> None:
    """The journey's new state in one UPDATE, only if no other observation wrote since it was
    read (``version``); a 409 otherwise."""
    values = {
        "belief": belief_filter.to_mapping(space, belief),
        "state": row.state,
        "route": row.route,
        "observations": row.observations,
        "photos": row.photos,
        "steps": row.steps,
        "last_answer": body,
        "updated_at": utcnow(),
        "version": read_version + 1,
    }
    written = rowcount(
        session,
        update(Journey)
        .where(Journey.id == journey_id, Journey.version == read_version)
        .values(**values)
        .execution_options(synchronize_session=False),
    )
    if not written:
        raise Conflict(
            f"journey {journey_id!r} was updated by another observation meanwhile; send this one again",
            extra={"journey_id": journey_id},
        )


def journey_state(session: Session, building_id: int, journey_id: str) -> dict[str, Any]:
    """The journey's state, counts and last answer."""
    row = _journey(session, building_id, journey_id)
    return {
        "id": row.id,
        "state": row.state,
        "destination": row.destination,
        "observations": row.observations,
        "photos": row.photos,
        "steps": row.steps,
        "created_at": row.created_at.isoformat(),
        "expires_at": row.expires_at.isoformat(),
        "last_answer": row.last_answer,
    }


def delete_journey(session: Session, building_id: int, journey_id: str) -> None:
    """Delete the journey and all it kept."""
    session.delete(_journey(session, building_id, journey_id))
    session.flush()
