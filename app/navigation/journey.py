"""Where the user is during a journey: a discrete Bayes filter over the graph's places.

The belief is a probability vector over the states of a ``PlaceSpace``: the graph's
places, in the graph's tag order, plus one last state, "somewhere unmapped" (a room or
corridor the map does not hold). Each observation moves or reweighs it:

* ``predict_steps`` (the pedometer counted ``s`` steps): from place ``i`` the user is now
  at place ``j`` with probability proportional to ``exp(-(d_ij - s)^2 / (2 w^2))``, where
  ``d_ij`` is the shortest walk from ``i`` to ``j`` in steps (one-way links honoured,
  elevators left out: a ride counts no steps, it is a floor change) and
  ``w = step_error * s + step_slack``. The pedometer over- and under-counts by 10-30 %,
  which ``step_error`` (0.2) models; ``step_slack`` covers a place being a few steps wide
  and the count's own noise at a standstill. The kernel is normalised over the places
  reachable from ``i``, staying at ``i`` (``d = 0``) included. The belief stays discrete:
  a user who walked part of a long edge is counted at the place nearest along the way
  (halfway down an edge, either end is as likely). A share ``leave_map`` of the moved mass
  goes to the unmapped state, and a share ``rejoin_map`` of the unmapped mass comes back,
  spread evenly over the places. With a ``heading`` (the compass direction walked, degrees
  clockwise from north) each weight is multiplied by
  ``heading_floor + (1 - heading_floor) * exp(kappa * (cos(a) - 1))``, ``a`` the angle
  between the heading and the straight line from ``i`` to ``j`` (x east, y north, as the
  graph's coordinates); where that line is unknown (no coordinates, or ``j == i``) by the
  factor's mean over all directions, so that such places neither gain nor lose.
* ``predict_floor_change`` (the user went ``delta`` floors and the pedometer counted ``s``
  steps on the way, ``s`` 0 when none were sent): what a journey's observation with a
  ``floor_change`` uses, instead of ``predict_steps`` then a move between floors. From a place ``i``
  of floor ``f`` the user is at a place ``j`` of floor ``f + delta`` with probability
  proportional to ``exp(-(c_ij - s)^2 / (2 w^2))``, ``w`` as for the steps and ``c_ij`` the
  shortest way in counted steps: stairs count, an elevator ride counts none. The weights are
  taken relative to the best of ``i``'s targets, so the mass goes to the places that best
  fit the count however far they are; where no place of ``f + delta`` is within
  ``floor_change_reach`` counted steps, to the unmapped state. With steps, ``leave_map`` and
  ``rejoin_map`` apply as for the steps. A ride with no steps so lands at the elevator's
  place on the new floor, and a climb of the stairs counted in steps is not moved one floor
  by its steps and another by its floor change.
* ``observe_floor`` (the user says which floor): places of another known floor get
  likelihood 0, places of unknown floor ``unknown_floor_likelihood``, the unmapped state one
  over the number of floors (the rooms the map does not hold are on any floor alike: told
  the floor of a building of 25, the user is not off the map as often as on it).
* ``observe`` (a photo, or any evidence as a likelihood vector over the states).
  ``photo_likelihood`` turns a localize answer into one. Every state starts at 1 (the photo
  says nothing of it); the answer's place gets the likelihood ratio ``r`` that its confidence
  ``c`` would mean if it were calibrated (``c * (n - 1) / (1 - c)`` over ``n`` places: under
  an even prior over the places the belief gives it ``c``), raised to ``photo_power`` and
  capped by the answer's status (``localized_ratio``, ``uncertain_ratio``). The answer's
  look-alikes (the places of the same tag suffix on other floors, e.g. ``floor9/hallway``
  for ``floor3/hallway``, and for an answer that is not ``localized`` also the places whose
  new walks the training's walk probes took for the answer's place: ``learned_look_alikes``)
  get ``r ** look_alike_share`` (``localized_look_alike_share`` for a ``localized`` answer):
  a new user's photo tells the kind of place, not which of several identical floors. A good
  photo found nowhere makes the unmapped state ``not_found_ratio`` times likelier, and its
  best candidate (and that one's look-alikes) gets ``r ** not_found_best_share``. An answer
  that is not ``localized`` also says which places its verified shortlist voted for (the graph
  test's kept and rejected tags): each of those gets at least ``vote_kept_ratio`` or
  ``vote_rejected_ratio``. The ``k``-th photo of one standstill (no steps or floor change
  since the photo before) enters with the power ``k ** -standstill_decay``.
* ``at_place`` (the user confirms a place, or starts at a known one): the belief collapses.

Everything is numpy on float64 vectors of shape (n_places + 1,), the unmapped state last.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from app.errors import InvalidInput, NotFound
from app.navigation.graph import BuildingGraph, Link

__all__ = [
    "UNMAPPED",
    "JourneyConfig",
    "DEFAULT_CONFIG",
    "Candidate",
    "PlaceSpace",
    "uniform",
    "at_place",
    "predict_steps",
    "predict_floor_change",
    "observe_floor",
    "observe",
    "photo_likelihood",
    "standstill_weight",
    "look_alike_key",
    "learned_look_alikes",
    "ranked",
    "to_mapping",
    "from_mapping",
]

#: The key of the unmapped state in a belief's mapping form.
UNMAPPED = "__unmapped__"
#: Mass below this at a place is not moved (its Dijkstra is skipped); the kernel's result
#: differs from the exact one by at most this much per place.
NEGLIGIBLE = 1e-15
#: Places whose distances are found at once: a (block, n_places) float64 matrix, 40 MB
#: on the largest graph (5,000 places).
SOURCE_BLOCK = 1000
#: The weight of an elevator link in counted steps: a ride counts none, and a zero would
#: be no link at all to scipy's sparse graphs.
RIDE_STEPS = 1e-9
#: Graphs of at most this many places keep all their distances once found (8 MB at 1,000):
#: an observation's steps otherwise ran Dijkstra from every place the belief holds.
KEEP_ALL_DISTANCES = 1000


@dataclass(frozen=True, slots=True)
class JourneyConfig:
    """The filter's constants (see the module docstring): the motion's chosen by reasoning,
    the photo's and the status's on replayed journeys (docs/decisions/0039)."""

    step_error: float = 0.2
    step_slack: float = 3.0
    #: Kernel weights beyond this many widths past the counted steps are not computed
    #: (at 8, each is below 1e-13 of the largest).
    reach_widths: float = 8.0
    #: The share of the belief that walks off the map in one move (0.02 kept a held-out
    #: journey's belief off its place: decision 0041).
    leave_map: float = 0.01
    rejoin_map: float = 0.1
    floor_change_reach: float = 300.0
    unknown_floor_likelihood: float = 0.5
    #: How sharply a heading singles out a direction (von Mises concentration; 2 is about
    #: +-40 degrees), and the share of each weight a heading never takes away (a compass
    #: indoors is often wrong).
    heading_kappa: float = 2.0
    heading_floor: float = 0.1
    #: The unmapped state's prior share in ``uniform``.
    unmapped_prior: float = 0.05
    #: The photo likelihood (``photo_likelihood``, docs/decisions/0039 and 0041): the power
    #: on the ratio a confidence means and its caps by the answer's status (measured, neither
    #: helps: 1 and none); the share of it an answer's look-alikes get (an ``uncertain``
    #: answer hardly tells identical floors apart, 0.95 so that the place it names wins a
    #: tie; a ``localized`` one half in log terms); the unmapped state's ratio after a good
    #: photo found nowhere (a held-out walk's photo of a mapped place is found nowhere half
    #: the time, a photo from outside the map always: 2), and the share of the ratio its
    #: best candidate keeps; how fast a standstill's later photos count less (measured: not
    #: at all once the look-alikes share, 0); the highest confidence a photo is taken at (a
    #: certain photo would rule out every other place for good).
    photo_power: float = 1.0
    localized_ratio: float = math.inf
    uncertain_ratio: float = math.inf
    look_alike_share: float = 0.95
    localized_look_alike_share: float = 0.5
    not_found_ratio: float = 2.0
    standstill_decay: float = 0.0
    not_found_best_share: float = 0.75
    max_photo_confidence: float = 0.995
    #: The ratio a place gets when the graph test's vote over a photo's verified shortlist
    #: kept it, and when the vote counted it but rejected it, for an answer that is not
    #: ``localized`` (docs/decisions/0043: a held-out walk's photo found nowhere has its true
    #: place among the kept tags 18 % of the time, about 4 times chance; among the rejected
    #: 44 %, about 2 times).
    vote_kept_ratio: float = 3.0
    vote_rejected_ratio: float = 1.25
    #: A place a new walk's view of another was taken for at least this many times in the
    #: training's walk probes has that other place as a look-alike (``learned_look_alikes``;
    #: once is enough, docs/decisions/0042); ``math.inf`` keeps the tag names' alone.
    probe_look_alike_count: float = 1.0
    #: The belief's probability at its top place from which a journey says ``localized``
    #: (the single photo's 0.5 made a held-out journey wrong 8 % of the time).
    localized_at: float = 0.9


#: The filter's constants as chosen (docs/decisions/0039).
DEFAULT_CONFIG = JourneyConfig()


@dataclass(frozen=True, slots=True)
class Candidate:
    """A state of the belief and its probability; ``tag`` is ``UNMAPPED`` for the unmapped state."""

    tag: str
    probability: float


class PlaceSpace:
    """The states of a belief over ``graph``: its places in tag order, then the unmapped state."""

    __slots__ = (
        "graph",
        "tags",
        "index",
        "floors",
        "positions",
        "look_alikes",
        "_all",
        "_walking",
        "_counted",
        "_kept",
    )

    def __init__(self, graph: BuildingGraph) -> None:
        self.graph = graph
        self.tags: tuple[str, ...] = graph.tags
        self.index: dict[str, int] = {tag: i for i, tag in enumerate(self.tags)}
        #: (n_places,) float64: each place's floor, NaN where unknown.
        self.floors = np.array(
            [np.nan if place.floor is None else float(place.floor) for place in graph.places], dtype=np.float64
        )
        #: (n_places, 2) float64: each place's (x, y), NaN where unknown.
        self.positions = np.array(
            [(np.nan, np.nan) if not place.has_position else (place.x, place.y) for place in graph.places],
            dtype=np.float64,
        ).reshape(-1, 2)
        groups: dict[str, list[int]] = {}
        for i, tag in enumerate(self.tags):
            groups.setdefault(look_alike_key(tag), []).append(i)
        #: Each place's look-alikes: the other places of its ``look_alike_key`` (int64 arrays).
        self.look_alikes: tuple[np.ndarray, ...] = tuple(
            np.array([j for j in groups[look_alike_key(tag)] if j != i], dtype=np.int64)
            for i, tag in enumerate(self.tags)
        )
        n = len(self.tags)
        links = [
            (self.index[link.source], self.index[link.target], link) for tag in self.tags for link in graph.links(tag)
        ]

        def matrix(keep: list[tuple[int, int, Link]], rides_free: bool = False) -> sp.csr_matrix:
            rows = [i for i, _, _ in keep]
            cols = [j for _, j, _ in keep]
            data = [RIDE_STEPS if rides_free and link.via == "elevator" else float(link.steps) for _, _, link in keep]
            return sp.csr_matrix((data, (rows, cols)), shape=(n, n), dtype=np.float64)

        self._all = matrix(links)
        self._walking = matrix([item for item in links if item[2].via != "elevator"])
        self._counted = matrix(links, rides_free=True)
        #: {"all" | "walking" | "counted": (n_places, n_places) float64}, every shortest way, on small graphs.
        self._kept: dict[str, np.ndarray] = {}

    @property
    def size(self) -> int:
        """The number of states: places plus the unmapped one."""
        return len(self.tags) + 1

    @property
    def unmapped(self) -> int:
        """The index of the unmapped state."""
        return len(self.tags)

    def state(self, tag: str) -> int:
        if tag not in self.index:
            raise NotFound(f"unknown tag {tag!r}")
        return self.index[tag]

    def distances(
        self, sources: np.ndarray, limit: float = np.inf, *, walking: bool = False, counted: bool = False
    ) -> np.ndarray:
        """(len(sources), n_places) float64: the shortest ways in steps from each of the places
        ``sources`` to every place, inf past ``limit`` or where there is none. ``walking``: on
        foot only, without the elevators (a ride is no steps counted). ``counted``: in the steps
        a pedometer counts, an elevator ride counting none."""
        if not len(sources):
            return np.zeros((0, len(self.tags)), dtype=np.float64)
        mode = "counted" if counted else "walking" if walking else "all"
        links = {"counted": self._counted, "walking": self._walking, "all": self._all}[mode]
        if len(self.tags) <= KEEP_ALL_DISTANCES:
            if mode not in self._kept:
                # Threads may both fill it: each writes the same matrix.
                self._kept[mode] = csgraph.dijkstra(links, directed=True)
            found = self._kept[mode][sources]
            return np.where(found <= limit, found, np.inf)
        found = csgraph.dijkstra(links, directed=True, indices=sources, limit=limit)
        return np.atleast_2d(found)

    def distances_from(self, source: int, limit: float = math.inf, *, walking: bool = False) -> dict[int, int]:
        """{place: steps} of the places reachable from place ``source`` within ``limit``."""
        row = self.distances(np.array([source]), limit, walking=walking)[0]
        return {int(j): int(row[j]) for j in np.flatnonzero(np.isfinite(row))}


def look_alike_key(tag: str) -> str:
    """The part of a tag that look-alike places share: what follows its last ``/`` (the
    floor's prefix dropped, as ``floor3/hallway`` -> ``hallway``); a tag without one is its
    own key."""
    return tag.rsplit("/", 1)[-1] if "/" in tag else tag


def learned_look_alikes(
    space: PlaceSpace, confusions: Mapping[str, Mapping[str, int]] | None, config: JourneyConfig = JourneyConfig()
) -> tuple[np.ndarray, ...]:
    """Each state's look-alikes (int64 arrays, as ``space.look_alikes``): those of its tag's
    name, and the places whose new walks' views were taken for it at least
    ``probe_look_alike_count`` times. ``confusions``: {place named: {place shown: count}}
    (``calibration.probe_confusions``, kept with the index); tags not in ``space`` are left out."""
    out = [set(int(j) for j in alikes) for alikes in space.look_alikes]
    for named, shown in (confusions or {}).items():
        if named not in space.index:
            continue
        state = space.index[named]
        for tag, count in shown.items():
            if tag in space.index and tag != named and count >= config.probe_look_alike_count:
                out[state].add(space.index[tag])
    return tuple(np.array(sorted(alikes), dtype=np.int64) for alikes in out)


def _normalised(vector: np.ndarray) -> np.ndarray:
    total = float(vector.sum())
    if not math.isfinite(total) or total <= 0.0:
        raise InvalidInput("the evidence rules out every place")
    return vector / total


def uniform(space: PlaceSpace, config: JourneyConfig = JourneyConfig()) -> np.ndarray:
    """(n_places + 1,) float64: no idea where the user is (``unmapped_prior`` off the map)."""
    n = len(space.tags)
    belief = np.full(space.size, (1.0 - config.unmapped_prior) / n if n else 0.0, dtype=np.float64)
    belief[space.unmapped] = config.unmapped_prior if n else 1.0
    return belief


def at_place(space: PlaceSpace, tag: str) -> np.ndarray:
    """(n_places + 1,) float64: certainly at ``tag`` (``NotFound`` for an unknown tag)."""
    belief = np.zeros(space.size, dtype=np.float64)
    belief[space.state(tag)] = 1.0
    return belief


def _blocks(sources: np.ndarray) -> list[np.ndarray]:
    return [sources[k : k + SOURCE_BLOCK] for k in range(0, len(sources), SOURCE_BLOCK)]


def step_weights(distances: np.ndarray, steps: float, config: JourneyConfig) -> np.ndarray:
    """The step kernel's unnormalised weights of walking distances (any shape, float64,
    finite) after ``steps`` counted steps."""
    width = config.step_error * steps + config.step_slack
    return np.exp(-((distances - steps) ** 2) / (2.0 * width * width))


def heading_factors(
    space: PlaceSpace, sources: np.ndarray, targets: np.ndarray, heading: float, config: JourneyConfig
) -> np.ndarray:
    """(k,) float64: the heading factor of the way from each place of ``sources`` (k,) to
    the place of ``targets`` (k,) beside it (module docstring)."""
    kappa, keep = config.heading_kappa, config.heading_floor
    neutral = keep + (1.0 - keep) * float(np.i0(kappa)) * math.exp(-kappa)
    offsets = space.positions[targets] - space.positions[sources]
    lengths = np.hypot(offsets[:, 0], offsets[:, 1])
    rad = math.radians(heading)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosines = (offsets[:, 0] * math.sin(rad) + offsets[:, 1] * math.cos(rad)) / lengths
        factors = keep + (1.0 - keep) * np.exp(kappa * (cosines - 1.0))
    return np.where(np.isfinite(cosines), factors, neutral)


def predict_steps(
    space: PlaceSpace,
    belief: np.ndarray,
    steps: int,
    config: JourneyConfig = JourneyConfig(),
    heading: float | None = None,
) -> np.ndarray:
    """The belief (n_places + 1,) float64 after the user walked ``steps`` counted steps,
    towards ``heading`` (degrees clockwise from north) when given."""
    if steps < 0:
        raise InvalidInput(f"steps must be 0 or more, got {steps}")
    if heading is not None and not math.isfinite(heading):
        raise InvalidInput(f"heading must be a finite number of degrees, got {heading}")
    if steps == 0:
        return belief.copy()
    n = len(space.tags)
    width = config.step_error * steps + config.step_slack
    limit = steps + config.reach_widths * width
    moved = np.zeros(space.size, dtype=np.float64)
    for block in _blocks(np.flatnonzero(belief[:n] > NEGLIGIBLE)):
        distances = space.distances(block, limit, walking=True)
        # Only the (source, place) pairs within reach: a few per row on a real graph.
        rows, targets = np.nonzero(np.isfinite(distances))
        weights = step_weights(distances[rows, targets], steps, config)
        if heading is not None:
            weights *= heading_factors(space, block[rows], targets, heading, config)
        # Every row holds its own place at distance 0, with a positive weight.
        totals = np.bincount(rows, weights=weights, minlength=len(block))
        moved[:n] += np.bincount(targets, weights=belief[block[rows]] * weights / totals[rows], minlength=n)
    on_map = float(belief[:n].sum())
    off_map = float(belief[space.unmapped])
    out = moved * (1.0 - config.leave_map)
    if n:
        out[:n] += config.rejoin_map * off_map / n
    out[space.unmapped] = config.leave_map * on_map + (1.0 - config.rejoin_map) * off_map
    return _normalised(out)


def predict_floor_change(
    space: PlaceSpace, belief: np.ndarray, delta: int, steps: int = 0, config: JourneyConfig = JourneyConfig()
) -> np.ndarray:
    """The belief (n_places + 1,) float64 after the user went ``delta`` floors up (down if
    negative) with ``steps`` counted on the way (module docstring)."""
    if steps < 0:
        raise InvalidInput(f"steps must be 0 or more, got {steps}")
    if delta == 0:
        return predict_steps(space, belief, steps, config)
    n = len(space.tags)
    width = config.step_error * steps + config.step_slack
    moved = np.zeros(space.size, dtype=np.float64)
    known = ~np.isnan(space.floors)
    unknown = np.flatnonzero(~known & (belief[:n] > 0.0))
    moved[unknown] += belief[unknown]
    lost = 0.0
    for block in _blocks(np.flatnonzero(known & (belief[:n] > NEGLIGIBLE))):
        distances = space.distances(block, config.floor_change_reach, counted=True)
        rows, targets = np.nonzero(np.isfinite(distances))
        keep = space.floors[targets] == space.floors[block[rows]] + delta
        rows, targets = rows[keep], targets[keep]
        log_weights = -((distances[rows, targets] - steps) ** 2) / (2.0 * width * width)
        best = np.full(len(block), -np.inf)
        np.maximum.at(best, rows, log_weights)
        weights = np.exp(log_weights - best[rows])
        totals = np.bincount(rows, weights=weights, minlength=len(block))
        moved[:n] += np.bincount(targets, weights=belief[block[rows]] * weights / totals[rows], minlength=n)
        lost += float(belief[block[totals <= 0.0]].sum())
    if not steps:
        moved[space.unmapped] = belief[space.unmapped] + lost
        return _normalised(moved)
    on_map = float(belief[:n].sum()) - lost
    off_map = float(belief[space.unmapped]) + lost
    out = moved * (1.0 - config.leave_map)
    if n:
        out[:n] += config.rejoin_map * off_map / n
    out[space.unmapped] = config.leave_map * on_map + (1.0 - config.rejoin_map) * off_map
    return _normalised(out)


def floor_likelihood(space: PlaceSpace, floor: int, config: JourneyConfig = JourneyConfig()) -> np.ndarray:
    """(n_places + 1,) float64: the likelihood of "I am on ``floor``" at each state."""
    likelihood = np.where(space.floors == floor, 1.0, 0.0)
    known = space.floors[~np.isnan(space.floors)]
    likelihood[np.isnan(space.floors)] = config.unknown_floor_likelihood
    # The rooms the map does not hold are on any of the building's floors alike.
    return np.append(likelihood, 1.0 / max(len(np.unique(known)), 1))


def observe_floor(
    space: PlaceSpace, belief: np.ndarray, floor: int, config: JourneyConfig = JourneyConfig()
) -> np.ndarray:
    """The belief (n_places + 1,) float64 once the user said they are on ``floor``.

    When the belief had no mass left where the user says they are (not even off the
    map), it starts again from
    ``uniform`` restricted to that floor: the user's word is taken over the filter's."""
    likelihood = floor_likelihood(space, floor, config)
    posterior = belief * likelihood
    if float(posterior.sum()) <= 0.0:
        posterior = uniform(space, config) * likelihood
    return _normalised(posterior)


def observe(belief: np.ndarray, likelihood: np.ndarray) -> np.ndarray:
    """Bayes' rule: ``belief * likelihood``, normalised; both (n_places + 1,) float64.

    ``InvalidInput`` when the product is zero everywhere (the evidence rules out every
    state the belief allows)."""
    if likelihood.shape != belief.shape or not np.all(np.isfinite(likelihood)) or np.any(likelihood < 0):
        raise ValueError("the likelihood must be finite, non-negative and one value per state")
    return _normalised(belief * likelihood)


def standstill_weight(photos_here: int, config: JourneyConfig = JourneyConfig()) -> float:
    """The power a photo's likelihood enters with when it is the ``photos_here``-th (1, 2, ...)
    of one standstill."""
    return float(max(photos_here, 1)) ** -config.standstill_decay


def photo_likelihood(
    space: PlaceSpace,
    status: str,
    tag: str | None,
    confidence: float,
    config: JourneyConfig = JourneyConfig(),
    weight: float = 1.0,
    best: str | None = None,
    look_alikes: Sequence[np.ndarray] | None = None,
    kept: Sequence[str] = (),
    rejected: Sequence[str] = (),
) -> np.ndarray:
    """(n_places + 1,) float64: the likelihood of a localize answer (its ``status``, place
    ``tag``, ``confidence`` and, for a photo found nowhere, its ``best`` candidate) at each
    state, raised to ``weight`` (``standstill_weight``); see the module docstring. A ``tag``
    of None or unknown to ``space`` is a photo found nowhere. ``look_alikes``: each state's
    look-alikes (``learned_look_alikes``), ``space.look_alikes`` when None. ``kept`` and
    ``rejected``: the tags the graph test's vote kept and rejected (the answer's
    ``tests.graph``)."""
    n = len(space.tags)
    likelihood = np.ones(space.size, dtype=np.float64)
    if status != "localized":
        for places, vote_ratio in ((rejected, config.vote_rejected_ratio), (kept, config.vote_kept_ratio)):
            states = [space.index[t] for t in places if t in space.index]
            likelihood[states] = np.maximum(likelihood[states], vote_ratio)
    power = 1.0
    if tag is None or tag not in space.index:
        likelihood[space.unmapped] = config.not_found_ratio
        if best is None or best not in space.index or config.not_found_best_share <= 0.0:
            return likelihood**weight
        tag, power = best, config.not_found_best_share
    c = min(max(float(confidence), 0.0), config.max_photo_confidence)
    cap = config.localized_ratio if status == "localized" else config.uncertain_ratio
    ratio = max(1.0, min(cap, (c * (n - 1) / (1.0 - c)) ** config.photo_power)) ** power
    state = space.index[tag]
    # A localized answer has cleared its place's look-alike inlier floor, which the same walk
    # probes set (docs/decisions/0027): their look-alikes would count against it twice.
    alikes = (space.look_alikes if look_alikes is None or status == "localized" else look_alikes)[state]
    share = config.localized_look_alike_share if status == "localized" else config.look_alike_share
    likelihood[alikes] = np.maximum(likelihood[alikes], ratio**share)
    likelihood[state] = max(likelihood[state], ratio)
    return likelihood**weight


def ranked(space: PlaceSpace, belief: np.ndarray, limit: int = 10) -> list[Candidate]:
    """The ``limit`` likeliest states, likeliest first (ties by state order)."""
    order = np.argsort(-belief, kind="stable")[:limit]
    tags = (*space.tags, UNMAPPED)
    return [Candidate(tags[i], float(belief[i])) for i in order]


def to_mapping(space: PlaceSpace, belief: np.ndarray) -> dict[str, float]:
    """The belief as {tag: probability} (``UNMAPPED`` for the unmapped state), zeros left out."""
    tags = (*space.tags, UNMAPPED)
    return {tags[i]: float(belief[i]) for i in np.flatnonzero(belief > 0.0)}


def from_mapping(
    space: PlaceSpace, mapping: Mapping[str, float], config: JourneyConfig = JourneyConfig()
) -> np.ndarray:
    """A belief (n_places + 1,) float64 from ``to_mapping``'s form over a possibly changed
    graph: tags no longer in it are dropped; ``uniform`` when nothing is left."""
    belief = np.zeros(space.size, dtype=np.float64)
    for tag, p in mapping.items():
        if tag == UNMAPPED:
            belief[space.unmapped] = p
        elif tag in space.index:
            belief[space.index[tag]] = p
    if float(belief.sum()) <= 0.0:
        return uniform(space, config)
    return belief / belief.sum()
