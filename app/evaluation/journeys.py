"""The journey protocol: replaying recorded frames as journeys through the building's graph.

A journey is the shortest route between two places of the graph, both with frames to
replay, drawn by a seeded generator. Each place passed contributes ``frames_per_place``
consecutive frames of one of its walks, one photo per observation; a place without frames
(or an elevator hall passed inside one ride) contributes none, and its steps go with the next
observation. Between two observations:

- the steps are the walked legs' step counts, each times a pedometer error of
  ``1 +- U(0.1, 0.3)`` (over- or under-counted by 10-30 %, either way as likely), rounded;
- the floors changed on the elevator and stairs legs are sent as ``floor_change``, with the
  steps counted on the way (the service takes them as one move to the new floor); a stair
  flight's steps are counted as a pedometer counts them, an elevator ride adds none, and
  consecutive elevator legs are one ride (no photo of the halls passed);
- a floor change at a place without frames is sent at once, as an observation without a
  photo (``Sighting.row`` None), so that later steps come after it;
- frames of the same place follow with no steps.

With ``off_route_share`` that share of the journeys leaves its route once: at a place of the
route before the destination, the replay takes a walking link to a neighbouring place that is
not on the route and has frames, replays that place's frames, and ends there.

Frame pools (``journey_split``), gallery as in the single-photo protocols:

- ``stride``: the ``split == "query"`` frames, mapped with ``split == "gallery"`` (``stride_split``);
- ``heldout``: each multi-walk place's held-out walk (``heldout_walk_split``); places filmed
  in one walk only have no frames to replay, so journeys start and end at held-out places.

Nothing here calls a service: ``app.evaluation.runner`` replays the journeys through
``app.services.journeys`` and judges them with ``app.evaluation.metrics``.
"""

from __future__ import annotations

import random
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

from app.errors import InvalidInput
from app.evaluation.manifest import ManifestRow
from app.evaluation.metrics import Answer
from app.evaluation.protocols import heldout_walk_split, stride_split
from app.navigation.graph import BuildingGraph, Link
from app.navigation.routing import shortest_route

__all__ = [
    "JOURNEY",
    "JOURNEY_VARIANTS",
    "KNOWN",
    "Sighting",
    "ReplayJourney",
    "Replayed",
    "journey_split",
    "frame_pool",
    "make_journeys",
    "pedometer_factor",
]

#: The protocol's name on ``wayfinder eval --protocol``.
JOURNEY = "journey"
JOURNEY_VARIANTS = ("stride", "heldout")
#: What a journey is told at its start: its first place, only its floor, or nothing.
KNOWN = ("start", "floor", "none")
#: The pedometer's relative error, drawn uniformly in this range, over or under.
PEDOMETER_ERROR = (0.1, 0.3)


@dataclass(frozen=True)
class Sighting:
    """One observation of a replay at place ``tag``: the photo ``row`` (None: motion only),
    the ``steps`` counted and the ``floor_change`` since the previous observation (0: none),
    and whether the replay has left its planned route (``off_route``: ``tag`` is not on it)."""

    tag: str
    row: ManifestRow | None
    steps: int = 0
    floor_change: int = 0
    off_route: bool = False


@dataclass(frozen=True)
class ReplayJourney:
    """A journey to replay: its planned ``route`` (tags, start first), the observations in
    order, and the index of the first off-route observation (``None``: it stays on route)."""

    index: int
    route: tuple[str, ...]
    start_floor: int | None
    sightings: tuple[Sighting, ...]
    left_at: int | None = None

    @property
    def start(self) -> str:
        return self.route[0]

    @property
    def destination(self) -> str:
        return self.route[-1]


@dataclass(frozen=True)
class Replayed:
    """One replayed observation: the journey's answer and the single photo's localize answer
    of the same frame (None without a photo), both as ``Answer``, and what the journey said
    about the route."""

    journey: int
    sighting: Sighting
    answer: Answer
    photo: Answer | None
    flagged_off_route: bool
    arrived: bool


def journey_split(rows: Sequence[ManifestRow], variant: str) -> tuple[list[ManifestRow], list[ManifestRow]]:
    """(gallery rows to map, frames to replay) of a journey ``variant`` (``JOURNEY_VARIANTS``)."""
    if variant == "stride":
        split = stride_split(rows)
    elif variant == "heldout":
        split = heldout_walk_split(rows)
    else:
        raise ValueError(f"unknown journey variant {variant!r}; choose from {', '.join(JOURNEY_VARIANTS)}")
    return split.gallery, [question.current for question in split.questions]


def frame_pool(frames: Sequence[ManifestRow]) -> dict[str, list[list[ManifestRow]]]:
    """tag -> its walks' frames, each walk in frame order (rows without a walk form one walk)."""
    walks: dict[tuple[str, str | None], list[ManifestRow]] = defaultdict(list)
    for row in frames:
        walks[(row.tag, row.walk)].append(row)
    pool: dict[str, list[list[ManifestRow]]] = defaultdict(list)
    for (tag, _), rows in sorted(walks.items(), key=lambda item: (item[0][0], item[0][1] or "")):
        pool[tag].append(sorted(rows, key=lambda r: (r.frame if r.frame is not None else r.line, r.line)))
    return dict(pool)


def pedometer_factor(rng: random.Random) -> float:
    """The pedometer's count over the true steps: ``1 +- U(0.1, 0.3)``."""
    error = rng.uniform(*PEDOMETER_ERROR)
    return 1.0 + error if rng.random() < 0.5 else 1.0 - error


class _Replay:
    """Accumulates the motion between photos and turns places into sightings."""

    def __init__(self, graph: BuildingGraph, pool: dict[str, list[list[ManifestRow]]], frames: int, rng) -> None:
        self.graph, self.pool, self.frames, self.rng = graph, pool, frames, rng
        self.steps = 0.0
        self.floors = 0
        self.sightings: list[Sighting] = []

    def move(self, link: Link) -> None:
        if link.via in ("elevator", "stairs"):
            source, target = self.graph.place(link.source).floor, self.graph.place(link.target).floor
            if source is not None and target is not None:
                self.floors += target - source
        if link.via != "elevator":
            # A pedometer counts the steps of a stair flight too; a ride, none.
            self.steps += link.steps * pedometer_factor(self.rng)

    def _add(self, tag: str, row: ManifestRow | None, off_route: bool) -> None:
        self.sightings.append(Sighting(tag, row, round(self.steps), self.floors, off_route))
        self.steps, self.floors = 0.0, 0

    def visit(self, tag: str, off_route: bool = False) -> None:
        walks = self.pool.get(tag)
        if not walks:
            if self.floors:
                self._add(tag, None, off_route)
            return  # passed without a photo: the steps go with the next one
        walk = self.rng.choice(walks)
        first = self.rng.randrange(max(1, len(walk) - self.frames + 1))
        for row in walk[first : first + self.frames]:
            self._add(tag, row, off_route)


def _leave_candidates(graph: BuildingGraph, route, pool) -> list[tuple[int, Link]]:
    """(index on the route, walking link to a neighbour off the route with frames)."""
    on_route = set(route.tags)
    legs = route.legs
    found = []
    for k, tag in enumerate(route.tags[:-1]):
        if 0 < k and legs[k - 1].via == "elevator" and legs[k].via == "elevator":
            continue  # inside a ride
        for link in graph.links(tag):
            if link.via == "walk" and link.target not in on_route and pool.get(link.target):
                found.append((k, link))
    return found


def make_journeys(
    graph: BuildingGraph,
    pool: dict[str, list[list[ManifestRow]]],
    count: int,
    seed: int = 0,
    frames_per_place: int = 3,
    off_route_share: float = 0.0,
) -> list[ReplayJourney]:
    """``count`` journeys between random pairs of places with frames (module docstring);
    the same arguments give the same journeys. ``ValueError`` when fewer than two places of
    the graph have frames, or no pair of them is connected."""
    if count < 1:
        raise ValueError(f"journeys must be 1 or more, got {count}")
    if frames_per_place < 1:
        raise ValueError(f"frames per place must be 1 or more, got {frames_per_place}")
    if not 0.0 <= off_route_share <= 1.0:
        raise ValueError(f"the off-route share must be in [0, 1], got {off_route_share}")
    places = sorted(tag for tag in pool if tag in graph and pool[tag])
    if len(places) < 2:
        raise ValueError(f"journeys need two places of the graph with frames; {len(places)} have")
    rng = random.Random(seed)
    journeys: list[ReplayJourney] = []
    for _ in range(count * 100):
        if len(journeys) == count:
            break
        start, destination = rng.sample(places, 2)
        try:
            route = shortest_route(graph, start, destination)
        except InvalidInput:
            continue  # not connected
        leave = rng.random() < off_route_share
        candidates = _leave_candidates(graph, route, pool) if leave else []
        leaving = rng.choice(candidates) if candidates else None
        replay = _Replay(graph, pool, frames_per_place, rng)
        replay.visit(route.source)
        left_at: int | None = None
        for k, leg in enumerate(route.legs):
            if leaving is not None and leaving[0] == k:
                replay.move(leaving[1])
                left_at = len(replay.sightings)
                replay.visit(leaving[1].target, off_route=True)
                break
            replay.move(Link(leg.source, leg.target, leg.steps, leg.via))
            riding_on = leg.via == "elevator" and k + 1 < len(route.legs) and route.legs[k + 1].via == "elevator"
            if not riding_on:
                replay.visit(leg.target)
        journeys.append(
            ReplayJourney(len(journeys), route.tags, graph.place(start).floor, tuple(replay.sightings), left_at)
        )
    if len(journeys) < count:
        raise ValueError(f"only {len(journeys)} of {count} journeys found a route; is the graph connected?")
    return journeys
