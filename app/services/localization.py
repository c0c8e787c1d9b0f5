"""Localizing a photo (or a short sequence) and routing from there.

``localize`` decodes and describes each photo, runs the vision pipeline of
``app.vision.localizer`` against the building's serving index, combines the views
when there are several, turns the evidence into a calibrated confidence and a
status, and adds spoken directions when a destination was asked for. With
``scorer="fabmap"`` the places are ranked by the FAB-MAP posterior instead, and the
status follows FAB-MAP's own rule (``StatusConfig.fabmap_threshold``). A server keeps
the buildings' graphs it read in a ``GraphCache`` until their ``graph_version`` moves.

Hints (``floor``, ``near``) say where the user can be: the places of that floor (and those
of no known floor), and the places within ``HintConfig.near_steps`` walking steps of the
``near`` place. The photo is first localized as without them. When its answer is localized
at a place the hints allow, it stands. Otherwise the views are localized again against the
allowed places' images only (the other places' images are no competitors: a look-alike on
another floor no longer lowers the confidence), and that answer is given, with one check:
when the photo alone placed the user somewhere the hints rule out, the allowed answer
keeps its confidence only if its best image has ``HintConfig.evidence_ratio`` of the
excluded answer's inliers; else its confidence is at most what the photo alone left to
the other places (``1 - c``), it is never ``localized``, and ``advice`` says the photo and
the hint disagree.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Mapping
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.config import Settings
from app.errors import Conflict, InvalidInput, NotFound, UnknownPlace, WayfinderError
from app.models import Building
from app.navigation.graph import BuildingGraph
from app.navigation.instructions import spoken_instructions
from app.navigation.journey import JourneyConfig, PlaceSpace, learned_look_alikes
from app.navigation.routing import Route, resolve_place, shortest_route
from app.services.buildings import get_building
from app.services.graph import get_graph, graph_spec
from app.services.images import feature_config, named_error
from app.services.serving import IndexRegistry, ServingIndex
from app.vision import decode, features, graph_test, localizer, quality, ranking
from app.vision import status as status_rule
from app.vision.confidence import Evidence
from app.vision.map_index import MapIndex
from app.vision.sequence import combine_sequence

__all__ = [
    "SCORERS",
    "MAX_VIEWS",
    "View",
    "parse_tests",
    "check_view_count",
    "load_graph",
    "GraphCache",
    "HintConfig",
    "HINTS",
    "check_floor",
    "known_floors",
    "hint_places",
    "adjacency",
    "localizer_config",
    "PhotoRecipe",
    "photo_recipe",
    "localize",
    "describe",
    "decide",
    "answer",
    "route",
    "route_body",
]

SCORERS = localizer.SCORERS
MAX_VIEWS = 5


def parse_tests(raw: str | None, n_views: int) -> tuple[str, ...]:
    """``"homography,graph"`` -> the tests to run. ``None`` or empty: every test that
    applies (``sequence`` needs two or more photos). Unknown names get a 422."""
    if raw is None or not raw.strip():
        chosen = set(localizer.TESTS)
    elif raw.strip().lower() == "none":
        chosen = set()
    else:
        chosen = {part.strip().lower() for part in raw.split(",") if part.strip()}
        if not chosen:
            raise InvalidInput(f"tests {raw!r} names no test; choose from {', '.join(localizer.TESTS)} (or 'none')")
        if "none" in chosen:
            raise InvalidInput("tests: 'none' stands alone; it cannot be combined with other tests")
        unknown = sorted(chosen - set(localizer.TESTS))
        if unknown:
            raise InvalidInput(
                f"unknown test(s) {', '.join(unknown)}; choose from {', '.join(localizer.TESTS)} (or 'none')"
            )
    if n_views < 2:
        chosen.discard("sequence")
    return tuple(t for t in localizer.TESTS if t in chosen)


def check_view_count(n_images: int) -> None:
    """A localize request's shape: 1 to ``MAX_VIEWS`` photos, else a 422 that says so. The
    route checks it before reading the uploads, ``localize`` for every other caller."""
    if n_images == 0:
        raise InvalidInput("no image was sent; send 1 to 5 files as 'images' (or one as 'image')")
    if n_images > MAX_VIEWS:
        raise InvalidInput(f"{n_images} images were sent; send at most {MAX_VIEWS}")


def load_graph(session: Session, building_id: int) -> BuildingGraph:
    return BuildingGraph.from_spec(*graph_spec(*get_graph(session, building_id)))


class GraphCache:
    """Each building's graph as last read, kept while the building's ``graph_version``
    (counted up by every ``replace_graph``, in the same transaction) stays the same.

    Read on every request, the graph cost a localize request about 2.8 ms: two queries,
    then validating and building it (59 places and 70 edges on ie-tower-dev; an ad-hoc
    timing). The key holds the building's creation time too: SQLite may give a deleted
    building's id to the next building, whose version starts again at 0. At most
    ``max_buildings`` graphs are kept, the least recently used are dropped. Thread-safe.
    """

    def __init__(self, max_buildings: int = 256) -> None:
        if max_buildings < 1:
            raise ValueError("max_buildings must be >= 1")
        self.max_buildings = max_buildings
        self._lock = threading.Lock()
        self._graphs: OrderedDict[int, tuple[tuple[Any, int], BuildingGraph]] = OrderedDict()
        # Each kept graph's PlaceSpace, built on first use: its distance matrices cost a journey's
        # observation more than its filter's arithmetic.
        self._spaces: dict[int, tuple[BuildingGraph, PlaceSpace]] = {}
        # Each kept space's look-alikes learned from a map's walk probes, with the objects they
        # came from (an id alone may be reused).
        self._learned: dict[int, tuple[PlaceSpace, Any, float, tuple[np.ndarray, ...]]] = {}
        self.reads = 0

    def graph(self, session: Session, building: Building) -> BuildingGraph:
        """``building``'s graph, read through ``session`` unless the one kept is current.

        If a replacement commits between the building's read and the graph's (possible
        under read committed, and on SQLite outside a write), the newer graph is
        kept under the older version, and the next request, which reads the newer
        version, reads the graph again."""
        key = (building.created_at, building.graph_version)
        with self._lock:
            kept = self._graphs.get(building.id)
            if kept is not None and kept[0] == key:
                self._graphs.move_to_end(building.id)
                return kept[1]
        graph = load_graph(session, building.id)
        with self._lock:
            self.reads += 1
            self._graphs[building.id] = (key, graph)
            self._graphs.move_to_end(building.id)
            while len(self._graphs) > self.max_buildings:
                dropped, _ = self._graphs.popitem(last=False)
                self._spaces.pop(dropped, None)
                self._learned.pop(dropped, None)
        return graph

    def space(self, session: Session, building: Building) -> PlaceSpace:
        """The ``PlaceSpace`` of ``building``'s current graph (``graph``), kept with it."""
        graph = self.graph(session, building)
        with self._lock:
            kept = self._spaces.get(building.id)
            if kept is not None and kept[0] is graph:
                return kept[1]
        space = PlaceSpace(graph)
        with self._lock:
            if building.id in self._graphs:
                self._spaces[building.id] = (graph, space)
        return space

    def look_alikes(
        self,
        building_id: int,
        space: PlaceSpace,
        confusions: Mapping[str, Mapping[str, int]] | None,
        config: JourneyConfig,
    ) -> tuple[np.ndarray, ...] | None:
        """``journey.learned_look_alikes`` of ``building_id``'s ``space`` and its map's walk-probe
        ``confusions``, kept while both stay the same objects; None without confusions (the
        tag names' look-alikes alone)."""
        if not confusions:
            return None
        count = config.probe_look_alike_count
        with self._lock:
            kept = self._learned.get(building_id)
            if kept is not None and kept[0] is space and kept[1] is confusions and kept[2] == count:
                return kept[3]
        learned = learned_look_alikes(space, confusions, config)
        with self._lock:
            if building_id in self._graphs:
                self._learned[building_id] = (space, confusions, count, learned)
        return learned


@dataclass(frozen=True)
class HintConfig:
    """How ``localize``'s hints restrict and weigh its answer (module docstring); chosen by
    reasoning, not yet tuned on recorded questions."""

    #: How far on foot (elevators left out: after a ride, say the floor) "a moment ago" reaches.
    near_steps: float = 60.0
    #: The share of an excluded answer's inliers the allowed answer's best image needs to keep
    #: its own confidence: a look-alike on another floor matches about as well.
    evidence_ratio: float = 0.5


HINTS = HintConfig()


def known_floors(graph: BuildingGraph) -> list[int]:
    """The floors of ``graph``'s places, ascending (places of no known floor left out)."""
    return sorted({place.floor for place in graph.places if place.floor is not None})


def check_floor(graph: BuildingGraph, floor: int) -> None:
    """A 422 naming ``floor`` when no place of ``graph`` is on it."""
    floors = known_floors(graph)
    if floor not in floors:
        known = ", ".join(map(str, floors)) if floors else "none (no place has a floor)"
        raise InvalidInput(f"floor: the building has no floor {floor}; its floors are {known}")


def hint_places(
    space: PlaceSpace, floor: int | None, near: str | None, config: HintConfig = HINTS
) -> tuple[frozenset[str] | None, str | None]:
    """(the tags the hints allow, or None without hints; ``near`` resolved to its tag).
    ``floor``: its places and those of no known floor. ``near``: a tag or place name
    (``resolve_place``); the places within ``config.near_steps`` of it on foot. A 422 names
    the field of an unknown floor or place, or both when no place satisfies them together."""
    if floor is None and near is None:
        return None, None
    graph = space.graph
    allowed = set(space.tags)
    if floor is not None:
        check_floor(graph, floor)
        allowed = {p.tag for p in graph.places if p.floor is None or p.floor == floor}
    near_tag = resolve_place(graph, near, role="near") if near is not None else None
    if near_tag is not None:
        reach = space.distances_from(space.index[near_tag], config.near_steps, walking=True)
        allowed &= {space.tags[i] for i in reach}
        if not allowed:
            raise UnknownPlace(
                f"near, floor: no place of floor {floor} is within {config.near_steps:g} steps of "
                f"{graph.place(near_tag).name!r} on foot; after an elevator ride, send the floor alone",
                extra={"candidates": []},
            )
    return frozenset(allowed), near_tag


def adjacency(graph: BuildingGraph) -> graph_test.Adjacency:
    def adjacent(a: str, b: str) -> bool:
        return a in graph and b in graph and graph.are_adjacent(a, b)

    return adjacent


def localizer_config(settings: Settings) -> localizer.LocalizerConfig:
    """The default preset, verifying on this server's threads (``cpu_workers``)."""
    default = localizer.PRESETS["default"]
    return localizer.with_overrides(default, verify=replace(default.verify, workers=settings.cpu_workers))


def query_keypoint_cap(map_cap: int, query_cap: int) -> int:
    """The keypoint cap of a photo to localize: the tighter of the map's and the
    server's (0 means no cap on either side)."""
    caps = [c for c in (map_cap, query_cap) if c > 0]
    return min(caps) if caps else 0


@dataclass
class View:
    keypoints: int
    query: ranking.QueryFeatures
    decode_ms: float
    features_ms: float
    photo: quality.PhotoQuality | None = None  # None where no image was decoded here


@dataclass(frozen=True)
class PhotoRecipe:
    """How a photo to localize against an index is decoded, described and given its words
    (``ef_search`` as in ``ranking.encode``). ``on_grid``: described on the dense grid
    (``features.extract``), as the map's images are (``MapIndex.on_grid``)."""

    decode: decode.DecodeConfig
    features: features.FeatureConfig
    ef_search: int
    on_grid: bool


def photo_recipe(serving: ServingIndex, settings: Settings, scorer: str = "tfidf") -> PhotoRecipe:
    """The recipe for a photo asked of ``serving`` with ``scorer``."""
    feature_cfg = dict(serving.map_index.config.get("features") or {})
    long_side = int(feature_cfg.get("long_side") or feature_config().long_side)
    # The photo is described as the map's images were, whatever this server's recipe is now.
    config = replace(features.config_from_record(feature_cfg), long_side=long_side)
    ef_search = 0
    if scorer == "tfidf":
        # FAB-MAP reads which words a photo lacks as evidence, so its photos keep as many
        # keypoints as the map's images did, and get their words by the same exact search
        # (docs/decisions/0009-query-keypoint-cap.md was measured so).
        config = replace(config, max_keypoints=query_keypoint_cap(config.max_keypoints, settings.query_max_keypoints))
        ef_search = localizer_config(settings).query_ef_search
    # Not by the photo's own size: a 400 px phone photo asked of a map of phone photos
    # would go on the grid and match nothing (0 of 133 ie-tower-dev stride questions
    # right, against 113 at detections), and a 640 px corridor frame asked of Corridor's
    # map would go to detections (0 of 111 against 99 on the grid; experiments/photo_sizes.py).
    on_grid = serving.map_index.on_grid and config.grid_step > 0
    return PhotoRecipe(
        decode.DecodeConfig(max_long_side=long_side, max_pixels=settings.max_image_pixels), config, ef_search, on_grid
    )


def photo_quality(gray: np.ndarray, feats: features.Features, recipe: PhotoRecipe) -> quality.PhotoQuality:
    """``quality.assess`` of a decoded (H, W) uint8 photo described as ``recipe`` says. Its
    fine detail counts only when the photo was described at detections at its own size or
    smaller: an upscaled photo's finest scale is the interpolation's, soft whatever the photo."""
    native = not recipe.on_grid and max(gray.shape) >= recipe.features.min_long_side
    return quality.assess(gray, len(feats), fine=quality.fine_detail(feats.octaves) if native else None)


def _describe(serving: ServingIndex, settings: Settings, name: str, data: bytes, scorer: str = "tfidf") -> View:
    recipe = photo_recipe(serving, settings, scorer)
    started = time.perf_counter()
    try:
        gray = decode.decode_gray(data, recipe.decode)
    except WayfinderError as exc:
        raise named_error(name, exc) from exc
    except Exception as exc:  # any other decoder failure is a bad photo, not a server error
        raise InvalidInput(f"{name}: the image could not be decoded") from exc
    decoded = time.perf_counter()
    feats = features.extract(gray, recipe.features, on_grid=recipe.on_grid)
    query = ranking.encode(serving.map_index, feats.keypoints, feats.descriptors, recipe.ef_search)
    photo = photo_quality(gray, feats, recipe)
    done = time.perf_counter()  # the photo's quality counts in the features stage
    return View(len(feats), query, (decoded - started) * 1000, (done - decoded) * 1000, photo)


def _place(graph: BuildingGraph, tag: str | None) -> dict[str, Any]:
    if tag is None or tag not in graph:
        return {"tag": tag, "name": tag, "floor": None}
    place = graph.place(tag)
    return {"tag": tag, "name": place.name, "floor": place.floor}


def route_body(graph: BuildingGraph, found: Route) -> dict[str, Any]:
    return {
        "from": found.source,
        "to": found.target,
        "total_steps": found.total_steps,
        "legs": [{"from": leg.source, "to": leg.target, "steps": leg.steps, "via": leg.via} for leg in found.legs],
        "instructions": spoken_instructions(graph, found),
    }


def route(session: Session, building_id: int, source: str, destination: str, graphs: GraphCache) -> dict[str, Any]:
    """Shortest route by steps between two places, each a tag or place name
    (``resolve_place``). ``graphs``: the server's kept graphs."""
    graph = graphs.graph(session, get_building(session, building_id))
    start = resolve_place(graph, source, role="start")
    target = resolve_place(graph, destination)
    return route_body(graph, shortest_route(graph, start, target))


def localize(
    session: Session,
    settings: Settings,
    registry: IndexRegistry,
    building_id: int,
    images: list[tuple[str, bytes]],
    destination: str | None = None,
    tests: str | None = None,
    scorer: str = "tfidf",
    threads: int | None = None,
    *,
    graphs: GraphCache,
    floor: int | None = None,
    near: str | None = None,
) -> dict[str, Any]:
    """The ``POST /localize`` use case. ``images``: (name, bytes), current view first.
    ``threads``: how many this request may compute on (default ``settings.cpu_workers``;
    the route passes its share from the admission gate). ``graphs``: the server's kept
    graphs. ``floor``, ``near``: the hints (module docstring)."""
    started = time.perf_counter()
    check_view_count(len(images))
    if scorer not in SCORERS:
        raise InvalidInput(f"unknown scorer {scorer!r}; choose from {', '.join(SCORERS)}")
    chosen = parse_tests(tests, len(images))
    try:
        building = get_building(session, building_id)
    except NotFound:
        registry.forget(building_id)  # deleted through another process: let its index go here too
        raise
    graph = graphs.graph(session, building)
    target = resolve_place(graph, destination) if destination else None
    allowed, near_tag = (
        hint_places(graphs.space(session, building), floor, near)
        if floor is not None or near is not None
        else (None, None)
    )
    if allowed is not None and scorer != "tfidf":
        raise InvalidInput("floor, near: the hints work with scorer=tfidf only")
    serving = registry.get(building_id)
    if scorer == "fabmap" and serving.map_index.fabmap is None:
        raise Conflict(
            f"building {building_id}'s index (version {serving.version}) was trained without "
            "FAB-MAP; train it again to use scorer=fabmap"
        )
    threads = settings.cpu_workers if threads is None else threads
    if len(images) > 1 and threads > 1:
        views, localized = _described_and_localized(serving, settings, graph, images, chosen, scorer, threads)
    else:
        views, localized = describe(serving, settings, images, scorer, threads), None
    if allowed is None:
        body = answer(serving, graph, settings, views, chosen, target, scorer, threads=threads, localized=localized)
    else:
        body = _hinted_answer(
            serving,
            graph,
            settings,
            views,
            chosen,
            target,
            threads,
            localized,
            allowed,
            {"floor": floor, "near": near_tag},
        )
    body["timings_ms"]["total"] = round((time.perf_counter() - started) * 1000, 2)
    return body


def _hinted_answer(
    serving: ServingIndex,
    graph: BuildingGraph,
    settings: Settings,
    views: list[View],
    chosen: tuple[str, ...],
    target: str | None,
    threads: int,
    localized: list[localizer.ViewResult] | None,
    allowed: frozenset[str],
    hints: dict[str, Any],
    config: HintConfig = HINTS,
) -> dict[str, Any]:
    """``answer`` under hints that allow only the places ``allowed`` (module docstring); the
    body's ``hints`` reports them and what the photo alone said."""
    alone = answer(serving, graph, settings, views, chosen, None, threads=threads, localized=localized)
    excluded = alone["tag"] is not None and alone["tag"] not in allowed
    report = {
        **hints,
        "places": len(allowed),
        "photo_alone": {k: alone[k] for k in ("status", "tag", "confidence")},
        "excluded": excluded,
        "restricted": False,
    }
    if alone["status"] == "localized" and not excluded:
        body = alone
    else:
        started = time.perf_counter()
        index = serving.map_index
        outside = {r for r, tag in enumerate(index.tags) if tag not in allowed}
        restricted = _localize_views(
            index, views, _view_tests(chosen), localizer_config(settings), adjacency(graph), "tfidf", threads, outside
        )
        body = answer(serving, graph, settings, views, chosen, None, threads=threads, localized=restricted)
        # The photo alone's stages, then the second localization's time as one stage.
        body["timings_ms"] = {**alone["timings_ms"], "hints": round((time.perf_counter() - started) * 1000, 2)}
        report["restricted"] = True
        if excluded:
            _doubt_the_hint(body, alone, graph, config)
    body["hints"] = report
    unreachable = _add_route(body, graph, body["tag"] if body["status"] == "localized" else None, target)
    if unreachable is not None:
        raise InvalidInput(unreachable.detail, extra={**unreachable.extra, "localization": body}) from unreachable
    return body


def _doubt_the_hint(body: dict[str, Any], alone: dict[str, Any], graph: BuildingGraph, config: HintConfig) -> None:
    """Weigh the hinted answer ``body`` against the photo alone's, which the hints ruled out:
    unless the allowed place matched about as well, its confidence is at most what the photo
    alone left to the other places, it is not ``localized``, and the advice says why."""
    as_good = body["evidence"]["best_inliers"] >= config.evidence_ratio * alone["evidence"]["best_inliers"]
    if body["status"] == "localized" and as_good:
        return
    if not as_good:
        body["confidence"] = round(min(body["confidence"], 1.0 - alone["confidence"]), 4)
    if body["status"] == "localized":
        body["status"] = "uncertain"
    place = graph.place(alone["tag"])
    where = f" on floor {place.floor}" if place.floor is not None else ""
    body["advice"] = (
        f"This looks like {place.name}{where}, which is not where you said you are. "
        "Take another photo, or say where you are."
    )


def describe(
    serving: ServingIndex,
    settings: Settings,
    images: list[tuple[str, bytes]],
    scorer: str = "tfidf",
    threads: int | None = None,
) -> list[View]:
    """Decode and describe each photo for ``scorer`` (in parallel on up to ``threads``,
    default ``settings.cpu_workers``, when there are several)."""
    threads = settings.cpu_workers if threads is None else threads

    # A typed function, not a lambda: mypy takes a lambda's *item for any number of arguments.
    def one(item: tuple[str, bytes]) -> View:
        return _describe(serving, settings, *item, scorer)

    if len(images) == 1 or threads <= 1:
        return [one(item) for item in images]
    with ThreadPoolExecutor(max_workers=min(len(images), threads)) as pool:
        return list(pool.map(one, images))


def decide(
    config: localizer.LocalizerConfig,
    evidence: Evidence,
    verified: bool,
    tag: str | None,
    calibration: dict,
) -> tuple[str, float]:
    """``app.vision.status.decide`` with ``config``'s thresholds: (status, confidence)."""
    thresholds = config.status
    return status_rule.decide(
        evidence,
        verified=verified,
        has_tag=tag is not None,
        tag=tag,
        calibration=calibration,
        min_inliers=config.min_inliers,
        localized_at=thresholds.localized_confidence,
        not_found_below=thresholds.not_found_confidence,
        localized_min_inliers=thresholds.localized_min_inliers,
        unverified_localized_at=thresholds.unverified_localized_confidence,
        look_alike_percentile=thresholds.look_alike_percentile,
        unprobed_min_inliers=thresholds.unprobed_min_inliers,
    )


def answer(
    serving: ServingIndex,
    graph: BuildingGraph,
    settings: Settings,
    views: list[View],
    chosen: tuple[str, ...],
    target: str | None = None,
    scorer: str = "tfidf",
    config: localizer.LocalizerConfig | None = None,
    threads: int | None = None,
    localized: list[localizer.ViewResult] | None = None,
) -> dict[str, Any]:
    """Localize described views (current first) and shape the response body.
    ``config``: the localizer's configuration (default: ``localizer_config(settings)``;
    benches pass variants). ``threads``: as in ``localize``. ``localized``: the views'
    results when they were localized already (``_described_and_localized``, with
    ``localizer_config(settings)``)."""
    started = time.perf_counter()
    index = serving.map_index
    config = config if config is not None else localizer_config(settings)
    adjacent = adjacency(graph)
    threads = settings.cpu_workers if threads is None else threads
    results = (
        localized
        if localized is not None
        else _localize_views(index, views, _view_tests(chosen), config, adjacent, scorer, threads)
    )
    timings = _stage_timings(views, results)
    place = _place_of(results, chosen, adjacent, scorer, timings)
    status, confidence = _status(config, index, graph, results, place, scorer)
    body = _answer_body(serving, graph, views, results[0], place, status, confidence, chosen, scorer)
    unreachable = _add_route(body, graph, place.tag if status == "localized" else None, target)
    timings["answer"] = (time.perf_counter() - started) * 1000
    body["timings_ms"] = {k: round(v, 2) for k, v in timings.items()}
    if unreachable is not None:
        # The contract's 422 for a destination that cannot be reached from here. It still
        # carries the answer: where the user is, which is what the photo was sent for.
        raise InvalidInput(unreachable.detail, extra={**unreachable.extra, "localization": body}) from unreachable
    return body


def _stage_timings(views: list[View], results: list[localizer.ViewResult]) -> dict[str, float]:
    """Milliseconds per stage. Each stage sums its time over the views; a sequence's views
    run in parallel, so the stages can add up to more than the total."""
    timings: dict[str, float] = {
        "decode": sum(v.decode_ms for v in views),
        "features": sum(v.features_ms for v in views),
    }
    for result in results:
        for stage, ms in result.timings_ms.items():
            timings[stage] = timings.get(stage, 0.0) + ms
    return timings


@dataclass
class _Place:
    """The answer's place and what it rests on: the current view's, or the sequence test's
    (``combined``; ``path``: the place of each view, current first). ``tests``: the report
    per test."""

    tag: str | None
    evidence: Evidence
    place_scores: dict[str, float]
    path: list[str | None]
    tests: dict[str, Any]
    combined: bool = False


def _place_of(
    results: list[localizer.ViewResult],
    chosen: tuple[str, ...],
    adjacent: graph_test.Adjacency,
    scorer: str,
    timings: dict[str, float],
) -> _Place:
    """The current view's place, or with the sequence test and several views, the place of
    the best path through them (its time goes into ``timings``)."""
    current = results[0]
    view_tags: list[str | None] = [r.tag for r in results]
    place = _Place(current.tag, current.evidence, current.place_scores, view_tags, dict(current.tests))
    if "sequence" not in chosen or len(results) < 2:
        return place
    clock = time.perf_counter()
    combined = combine_sequence(results, adjacent)
    timings["sequence"] = (time.perf_counter() - clock) * 1000
    place.tests["sequence"] = {
        "views": len(results),
        "view_tags": view_tags,
        "path": combined.view_tags,
        "agreeing_views": combined.agreeing_views,
        "changed_answer": combined.tag != current.tag,
    }
    place.tag, place.evidence, place.path = combined.tag, combined.evidence, combined.view_tags
    place.combined = True
    if scorer != "fabmap":  # FAB-MAP's scores are posteriors per view; a path's sum is not one
        place.place_scores = combined.tag_scores
    return place


def _status(
    config: localizer.LocalizerConfig,
    index: MapIndex,
    graph: BuildingGraph,
    results: list[localizer.ViewResult],
    place: _Place,
    scorer: str,
) -> tuple[str, float]:
    """(status, confidence) of ``place``: FAB-MAP's rule for its scorer, else ``decide``."""
    tag, current = place.tag, results[0]
    if scorer == "fabmap":
        # A sequence's probability: the mean posterior of each view at its place on the path.
        # Without the sequence test the answer is the current view's alone, and so is its
        # probability: the other photos neither lower nor raise it.
        if place.combined:
            probability = sum(
                r.place_scores.get(t, 0.0) if t is not None else 0.0 for r, t in zip(results, place.path, strict=True)
            ) / len(results)
        else:
            probability = current.place_scores.get(tag, 0.0) if tag is not None else 0.0
        status, confidence = status_rule.fabmap_decide(probability, tag is not None, config.status.fabmap_threshold)
    else:
        status, confidence = decide(config, place.evidence, current.verified, tag, index.calibration)
    if tag is not None and tag not in graph:
        # A place removed from the graph after its images were deleted: the index still
        # matches them until the next training, but there is no such place to be at (its
        # name would have been spoken as the bare tag). No place is named, so none is right.
        return "not_found", 0.0
    return status, confidence


def _answer_body(
    serving: ServingIndex,
    graph: BuildingGraph,
    views: list[View],
    current: localizer.ViewResult,
    place: _Place,
    status: str,
    confidence: float,
    chosen: tuple[str, ...],
    scorer: str,
) -> dict[str, Any]:
    """The response body, without its route and timings."""
    index, evidence = serving.map_index, place.evidence
    return {
        "status": status,
        **(_place(graph, place.tag) if status != "not_found" else {"tag": None, "name": None, "floor": None}),
        "confidence": round(confidence, 4),
        "candidates": _candidates(graph, place.place_scores, place.tag),
        "matches": [
            {
                "image_id": int(index.image_ids[m.row]),
                "tag": m.tag,
                "similarity": round(m.similarity, 4),
                "inliers": m.inliers,
                "view": 0,  # the current photo's: a sequence's answer may lie elsewhere on its path
            }
            for m in current.matches[:10]
        ],
        "scorer": scorer,
        # FAB-MAP ranks places itself: query expansion and the graph vote do not run with it.
        "tests": {"applied": [t for t in chosen if scorer != "fabmap" or t in localizer.FABMAP_TESTS], **place.tests},
        "evidence": {
            "best_inliers": round(float(evidence.best_inliers), 2),
            "second_inliers": round(float(evidence.second_inliers), 2),
            "vote_share": round(float(evidence.vote_share), 4),
            "views": int(evidence.views),
        },
        "index_version": serving.version,
        "keypoints": [v.keypoints for v in views],
        **_photo_report(views[0].photo, status),
    }


def _add_route(body: dict[str, Any], graph: BuildingGraph, at: str | None, target: str | None) -> InvalidInput | None:
    """Add the route from ``at`` (a localized answer's place) to ``target`` to ``body``;
    returns the 422 to raise when the two places are not connected."""
    if target is None or at is None:
        return None
    try:
        body["route"] = route_body(graph, shortest_route(graph, at, target))
    except InvalidInput as exc:
        return exc
    return None


def _photo_report(photo: quality.PhotoQuality | None, status: str) -> dict[str, Any]:
    """The current photo's quality and, when it was not placed and has a problem, what to
    say about it (``quality.ADVICE``)."""
    if photo is None:
        return {"photo": None, "advice": None}
    advice = quality.ADVICE[photo.problems[0]] if photo.problems and status != "localized" else None
    return {"photo": {**asdict(photo), "problems": list(photo.problems)}, "advice": advice}


def _localize_views(
    index: MapIndex,
    views: list[View],
    tests: tuple[str, ...],
    config: localizer.LocalizerConfig,
    adjacent: graph_test.Adjacency,
    scorer: str,
    workers: int,
    exclude: set[int] | None = None,
) -> list[localizer.ViewResult]:
    """``localizer.localize_view`` for each view, current first; a sequence's views run
    in parallel (their matching and RANSAC release the GIL), as ``describe`` does. The
    threads left over verify each view's candidates (``VerifyConfig.workers``): all of
    them for a single photo. ``exclude``: map rows left out (the places hints rule out)."""
    parallel_views = 1 if workers <= 1 else min(len(views), workers)
    config = _sharing_threads(config, workers, parallel_views)

    def one(view: View) -> localizer.ViewResult:
        return localizer.localize_view(index, view.query, tests, config, adjacent, exclude, scorer=scorer)

    if parallel_views == 1:
        return [one(view) for view in views]
    with ThreadPoolExecutor(max_workers=parallel_views) as pool:
        return list(pool.map(one, views))


def _sharing_threads(config: localizer.LocalizerConfig, threads: int, parallel: int) -> localizer.LocalizerConfig:
    """``config`` for views that run ``parallel`` at a time on ``threads`` threads: each
    verifies its candidates on the threads left over (never more than ``config`` says)."""
    per_view = max(1, min(config.verify.workers, threads // parallel))
    if per_view == config.verify.workers:
        return config
    return localizer.with_overrides(config, verify=replace(config.verify, workers=per_view))


def _view_tests(chosen: tuple[str, ...]) -> tuple[str, ...]:
    """The tests each view is localized with: all but the sequence test, which combines them."""
    return tuple(t for t in chosen if t != "sequence")


def _described_and_localized(
    serving: ServingIndex,
    settings: Settings,
    graph: BuildingGraph,
    images: list[tuple[str, bytes]],
    chosen: tuple[str, ...],
    scorer: str,
    threads: int,
) -> tuple[list[View], list[localizer.ViewResult]]:
    """A sequence's photos described (``describe``) and localized (``_localize_views``) on
    ``threads`` threads, each view localized as soon as its photo is described. In two
    phases (every photo described, then every view localized), the third photo of a
    sequence on two threads was described, and then localized, while one core idled.
    Returns both lists in the request's order; a bad photo raises as in ``describe``
    (the first bad one in the request's order)."""
    index = serving.map_index
    size = min(len(images), threads)
    # The views run beside each other and beside the photos still being described.
    config = _sharing_threads(localizer_config(settings), threads, size)
    tests, adjacent = _view_tests(chosen), adjacency(graph)
    views: list[View | None] = [None] * len(images)
    results: list[localizer.ViewResult | None] = [None] * len(images)
    pool = ThreadPoolExecutor(max_workers=size)
    try:
        in_order = [pool.submit(_describe, serving, settings, name, data, scorer) for name, data in images]
        describing: dict[Future, int] = {future: i for i, future in enumerate(in_order)}
        localizing: dict[Future, int] = {}
        while describing or localizing:
            done, _ = wait([*describing, *localizing], return_when=FIRST_COMPLETED)
            for future in done:
                if future in localizing:
                    results[localizing.pop(future)] = future.result()
                    continue
                i = describing.pop(future)
                if future.exception() is not None:
                    for earlier in in_order:
                        earlier.result()  # the first bad photo in the request's order raises
                view = views[i] = future.result()
                localizing[
                    pool.submit(localizer.localize_view, index, view.query, tests, config, adjacent, scorer=scorer)
                ] = i
    except BaseException:
        # The photos still being described finish before the request gives up its slot.
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return [v for v in views if v is not None], [r for r in results if r is not None]


def _candidates(graph: BuildingGraph, place_scores: dict[str, float], answer: str | None) -> list[dict[str, Any]]:
    """Up to 10 places with a score in 0..1, their share of the place evidence: the answer
    first (the graph test answers with the best verified image's place, which need not
    hold the most evidence), then by score. For a sequence, the evidence of its best path
    through each place, so every view counts, not the current one's alone."""
    scores = {tag: score for tag, score in place_scores.items() if tag in graph}
    answer = answer if answer in graph else None
    if answer is not None and answer not in scores:
        scores[answer] = 0.0
    total = sum(scores.values()) or 1.0
    ranked = sorted(scores.items(), key=lambda kv: (kv[0] != answer, -kv[1]))
    return [
        {"tag": tag, "name": _place(graph, tag)["name"], "score": round(score / total, 4)} for tag, score in ranked[:10]
    ]
