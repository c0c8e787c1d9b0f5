"""``wayfinder eval --protocol journey``: replay recorded frames as journeys through the service.

The map is built once, in process, as for the single-photo protocols (``runner.InProcess``,
gallery from ``journeys.journey_split``); the seeded journeys of ``journeys.make_journeys``
are then replayed once per ``--known`` value (``start``, ``floor``, ``none``: what
``create_journey`` is told) through ``app.services.journeys``: ``create_journey``, one
``observe_journey`` per frame (the photo, the steps and floor change since the previous
one), ``delete_journey``. The journeys' photos go through the real ``localization.localize``;
each frame's answer is kept and handed to later observations of the same frame (another
journey or another ``--known`` value), which is the answer localize gives it anyway, so
each frame costs one localize. That answer is also the single-photo answer reported beside
the journey's.

The pieces serve a sweep too (``experiments/journey_likelihood.py``): ``replay`` takes a
``Service`` (a building with its graph; no map when every answer is kept), a ``KeptLocalize``
filled from an earlier run, and the filter's ``JourneyConfig``.

Per ``--known`` value: ``<out>/<known>/report.json`` and ``summary.md`` (``write_report``
over the journey's answers, plus ``journey`` and ``photo`` figures), and one comparison
table in ``<out>/summary.md`` and ``<out>/report.json``.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import session_scope
from app.errors import WayfinderError
from app.evaluation.journeys import (
    JOURNEY,
    KNOWN,
    Replayed,
    ReplayJourney,
    frame_pool,
    journey_split,
    make_journeys,
)
from app.evaluation.manifest import read_manifest
from app.evaluation.metrics import Answer, bootstrap_intervals, off_route_figures, precision_above, summarize
from app.evaluation.report import markdown_table, write_report
from app.evaluation.runner import (
    EvalOptions,
    EvalResult,
    InProcess,
    _bar,
    _floors,
    _git_commit,
    _settings_meta,
    synthesize_graph,
    to_answer,
)
from app.navigation.graph import BuildingGraph
from app.navigation.journey import DEFAULT_CONFIG, JourneyConfig
from app.schemas.graph import GraphIn
from app.services import journeys as journey_service
from app.services import localization
from app.services.graph import graph_spec, specs_of
from app.services.serving import IndexRegistry

__all__ = [
    "run_journey_eval",
    "known_values",
    "journey_figures",
    "TABLE_COLUMNS",
    "KeptLocalize",
    "Service",
    "service_of",
    "replay",
    "off_route",
    "journey_graph",
]

#: The comparison table's columns.
TABLE_COLUMNS = [
    "answers",
    "place_top1",
    "share_localized",
    "precision_when_localized",
    "wrong_localized_share",
    "ece",
    "share_at_90",
    "precision_at_90",
    "share_noticed_within",
    "false_alarm_share",
    "wrong_arrivals",
]


#: The columns of the intervals' table: (figure, header).
INTERVAL_COLUMNS = [
    ("place_top1", "place top-1 %"),
    ("share_localized", "localized %"),
    ("wrong_localized_share", "localized & wrong %"),
    ("ece", "ECE"),
    ("precision_at_90", "precision at >= 0.9 %"),
]


def _by_journey(records: Sequence[Replayed]) -> list[list[Answer]]:
    """The answers of ``records``, one list per journey."""
    groups: dict[int, list[Answer]] = {}
    for record in records:
        groups.setdefault(record.journey, []).append(record.answer)
    return list(groups.values())


def _interval_cells(intervals: dict[str, list[float] | None]) -> dict[str, str]:
    """``bootstrap_intervals``' answer as table cells: ``"83.1-88.0"`` (shares in %), ``"-"``."""
    cells = {}
    for key, _ in INTERVAL_COLUMNS:
        bounds = intervals.get(key)
        if bounds is None:
            cells[key] = "-"
        elif key == "ece":
            cells[key] = f"{bounds[0]:.3f}-{bounds[1]:.3f}"
        else:
            cells[key] = f"{100 * bounds[0]:.1f}-{100 * bounds[1]:.1f}"
    return cells


def known_values(raw: str) -> list[str]:
    """``"start,floor"`` -> ``["start", "floor"]``; ``"all"`` -> every value of ``KNOWN``."""
    if raw.strip().lower() == "all":
        return list(KNOWN)
    values = [part.strip().lower() for part in raw.split(",") if part.strip()]
    unknown = [v for v in values if v not in KNOWN]
    if unknown or not values:
        raise ValueError(f"unknown --known value(s) {', '.join(unknown) or '(none)'}; choose from {', '.join(KNOWN)}")
    return list(dict.fromkeys(values))


def journey_figures(answers: Sequence[Answer]) -> dict[str, Any]:
    """The per-observation figures of ``answers``: ``summarize``'s metrics plus the share of
    answers at a confidence of 0.9 or more and their precision."""
    confident = precision_above(answers, 0.9)
    return {
        "answers": len(answers),
        **summarize(answers)["metrics"],
        "share_at_90": confident["share"],
        "precision_at_90": confident["precision"],
    }


class KeptLocalize:
    """``localization.localize``, each frame's answer kept for the frame's next observations
    (``answers``: {frame name: answer}, which may start filled from an earlier run)."""

    def __init__(self, answers: dict[str, dict[str, Any]] | None = None) -> None:
        self.answers: dict[str, dict[str, Any]] = dict(answers or {})

    def __call__(self, session, settings, registry, building_id, images, **kwargs) -> dict[str, Any]:
        key = images[0][0]
        if key not in self.answers:
            self.answers[key] = localization.localize(session, settings, registry, building_id, images, **kwargs)
        return copy.deepcopy(self.answers[key])


@dataclass(frozen=True)
class Service:
    """What a replay talks to: the settings, a session factory, the building (its graph put)
    and the registry serving its map (unused when every photo's answer is kept)."""

    settings: Settings
    session_factory: sessionmaker[Session]
    building_id: int
    registry: IndexRegistry


def service_of(backend: InProcess) -> Service:
    """The built ``backend``'s building, its map served."""
    # The map is built before any journey is replayed.
    assert backend.building_id is not None and backend.serving is not None
    registry = IndexRegistry()
    registry.swap(backend.building_id, backend.serving)
    return Service(backend.settings, backend.session_factory, backend.building_id, registry)


def replay(
    service: Service,
    journeys: Sequence[ReplayJourney],
    known: str,
    floor_of: dict[str, int],
    locate: KeptLocalize,
    progress: bool = False,
    config: JourneyConfig = DEFAULT_CONFIG,
    confusions: dict[str, dict[str, int]] | None = None,
) -> tuple[list[Replayed], list[str]]:
    """Every journey through the journeys service, told ``known`` at its start, its filter
    run with ``config`` (and the map's walk-probe ``confusions`` when the service has no
    index to read them from): the records of the photo observations, and the observations
    the service refused (as messages)."""
    graphs = localization.GraphCache()
    settings, factory, building, registry = (
        service.settings,
        service.session_factory,
        service.building_id,
        service.registry,
    )
    records: list[Replayed] = []
    errors: list[str] = []
    total = sum(len(j.sightings) for j in journeys)
    with _bar(total, "obs", f"journeys ({known} known)", progress) as bar:
        for journey in journeys:
            with session_scope(factory) as session:
                journey_id = journey_service.create_journey(
                    session,
                    settings,
                    graphs,
                    building,
                    destination=journey.destination,
                    start=journey.start if known == "start" else None,
                    floor=journey.start_floor if known == "floor" else None,
                    config=config,
                )["id"]
            for sighting in journey.sightings:
                row = sighting.row
                name = str(row.path) if row is not None else ""
                observation = journey_service.Observation(
                    images=((name, row.path.read_bytes()),) if row is not None else (),
                    steps=sighting.steps or None,
                    floor_change=sighting.floor_change or None,
                )
                bar.update(1)
                try:
                    with session_scope(factory) as session:
                        body = journey_service.observe_journey(
                            session,
                            settings,
                            registry,
                            graphs,
                            building,
                            journey_id,
                            observation,
                            locate=locate,
                            config=config,
                            confusions=confusions,
                        )
                except WayfinderError as exc:  # counted and reported; one refusal must not end a long run
                    errors.append(f"journey {journey.index}, {sighting.tag}: {exc.detail}")
                    continue
                if row is None:
                    continue  # motion only: no photo to judge the answer against
                records.append(
                    Replayed(
                        journey=journey.index,
                        sighting=sighting,
                        # The journey's own time is not comparable: a kept photo answer costs nothing.
                        answer=to_answer(row, body, floor_of, latency_ms={}),
                        photo=to_answer(row, locate.answers[name], floor_of),
                        flagged_off_route=bool(body["off_route"]),
                        arrived=bool(body["arrived"]),
                    )
                )
            with session_scope(factory) as session:
                journey_service.delete_journey(session, building, journey_id)
    return records, errors


def off_route(records: Sequence[Replayed]) -> dict[str, Any]:
    by_journey: dict[int, tuple[list[bool], list[bool]]] = {}
    for record in records:
        left, flagged = by_journey.setdefault(record.journey, ([], []))
        left.append(record.sighting.off_route)
        flagged.append(record.flagged_off_route)
    return off_route_figures(list(by_journey.values()), within=2)


def journey_graph(graph_doc: dict[str, Any]) -> BuildingGraph:
    nodes, edges = specs_of(GraphIn.model_validate(graph_doc))
    return BuildingGraph.from_spec(*graph_spec(nodes, [(e, e.from_tag, e.to_tag) for e in edges]))


def run_journey_eval(options: EvalOptions, out: Callable[[str], None] = print) -> EvalResult:
    """Build the map, replay the journeys once per ``options.known`` value, write the reports;
    see the module docstring. ``ValueError`` for a bad variant, ``known`` value, manifest or graph."""
    if options.url or options.client is not None:
        raise ValueError("the journey protocol runs in process; drop --url")
    knowns = known_values(options.known)
    started = time.perf_counter()
    commit = _git_commit()
    rows = read_manifest(options.manifest)
    gallery, frames = journey_split(rows, options.journey_variant)
    if not gallery:
        raise ValueError(f"{options.manifest}: the {options.journey_variant} journeys leave no gallery image")
    graph_doc = json.loads(Path(options.graph).read_text(encoding="utf-8")) if options.graph else synthesize_graph(rows)
    journeys = make_journeys(
        journey_graph(graph_doc),
        frame_pool(frames),
        options.journeys,
        options.seed,
        options.frames_per_place,
        options.off_route_share,
    )
    floor_of = _floors(graph_doc, rows)
    locate = KeptLocalize()
    replays, refused, seconds, build_s, index_meta, settings_meta = _build_and_replay(
        options, graph_doc, gallery, journeys, knowns, floor_of, locate
    )

    observations = sum(len(j.sightings) for j in journeys)
    meta: dict[str, Any] = {
        "manifest": str(Path(options.manifest).resolve()),
        "protocol": JOURNEY,
        "mode": "in-process",
        "journey_variant": options.journey_variant,
        "known": ",".join(knowns),
        "journeys": len(journeys),
        "seed": options.seed,
        "frames_per_place": options.frames_per_place,
        "off_route_share": options.off_route_share,
        "counts": {
            "gallery": len(gallery),
            "frames_available": len(frames),
            "observations_per_replay": observations,
            "motion_only_observations": sum(s.row is None for j in journeys for s in j.sightings),
            "distinct_frames": len(locate.answers),
            "off_route_journeys": sum(j.left_at is not None for j in journeys),
        },
        "settings": settings_meta,
        "index": index_meta,
        "seconds": {
            "build": round(build_s, 1),
            "replays": seconds,
            "total": round(time.perf_counter() - started, 1),
        },
        "git_commit": commit,
    }
    photo_answers = [r.photo for r in next(iter(replays.values())) if r.photo is not None]
    photo = journey_figures(photo_answers)
    per_known, paths, table = _write_reports(options, meta, replays, refused, photo)
    out(table)
    out(f"report: {paths['json']}  summary: {paths['summary']}")
    headline = per_known[knowns[0]]
    return EvalResult(
        metrics={k: v for k, v in headline.items() if isinstance(v, float)},
        ablation=None,
        answers={(known,): [r.answer for r in records] for known, records in replays.items()},
        meta=meta,
        paths=paths,
        table=table,
        extra={"journey": per_known, "photo": photo, "records": replays},
    )


def _build_and_replay(
    options: EvalOptions,
    graph_doc: dict[str, Any],
    gallery: list[Any],
    journeys: Sequence[ReplayJourney],
    knowns: list[str],
    floor_of: dict[str, int],
    locate: KeptLocalize,
) -> tuple[dict[str, list[Replayed]], dict[str, list[str]], dict[str, float], float, Any, Any]:
    """The map built once, then every journey replayed once per ``known`` value: the
    records, the refused observations and the seconds of each, the build's seconds, and the
    index's and the settings' metadata."""
    backend = InProcess(options.settings, options.progress, options.batch)
    try:
        build_started = time.perf_counter()
        backend.build(graph_doc, gallery, options.vocabulary_size)
        build_s = time.perf_counter() - build_started
        replays: dict[str, list[Replayed]] = {}
        refused: dict[str, list[str]] = {}
        seconds: dict[str, float] = {}
        service = service_of(backend)
        for known in knowns:
            replay_started = time.perf_counter()
            replays[known], refused[known] = replay(service, journeys, known, floor_of, locate, options.progress)
            seconds[known] = round(time.perf_counter() - replay_started, 1)
        return replays, refused, seconds, build_s, backend.index_config(), _settings_meta(backend)
    finally:
        backend.close()


def _write_reports(
    options: EvalOptions,
    meta: dict[str, Any],
    replays: dict[str, list[Replayed]],
    refused: dict[str, list[str]],
    photo: dict[str, Any],
) -> tuple[dict[str, Any], dict[str, Path], str]:
    """A report per ``known`` value, then the summary table and the top report: the
    figures per ``known`` value, the paths written and the table."""
    table_rows: list[dict[str, Any]] = []
    per_known: dict[str, Any] = {}
    paths: dict[str, Path] = {}
    for known, records in replays.items():
        answers = [r.answer for r in records]
        figures = {
            **journey_figures(answers),
            **off_route(records),
            # "You have arrived" said where the user was not: the journey's own dangerous answer.
            "wrong_arrivals": sum(r.arrived and not r.answer.correct for r in records),
            "refused": len(refused[known]),
            "intervals": bootstrap_intervals(_by_journey(records)),
        }
        folder = Path(options.out) / known
        written = write_report(folder, summarize(answers)["metrics"], None, {**meta, "known": known}, answers)
        report = json.loads(written["json"].read_text(encoding="utf-8"))
        report["journey"] = figures
        report["photo"] = photo
        report["arrived_journeys"] = len({r.journey for r in records if r.arrived})
        report["refused_observations"] = refused[known]
        written["json"].write_text(json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        paths[f"json_{known}"] = written["json"]
        per_known[known] = figures
        table_rows.append({"answers_of": f"journey, {known} known", **figures})
    table_rows.append({"answers_of": "single photo (same frames)", **photo})
    columns: list[str | tuple[str, str]] = [("answers_of", "answers of"), *TABLE_COLUMNS]
    table = markdown_table(table_rows, columns)
    intervals = markdown_table(
        [
            {"answers_of": f"journey, {known} known", **_interval_cells(f["intervals"])}
            for known, f in per_known.items()
        ],
        [("answers_of", "answers of"), *INTERVAL_COLUMNS],
    )
    Path(options.out).mkdir(parents=True, exist_ok=True)
    summary = Path(options.out) / "summary.md"
    summary.write_text(
        f"# Journey evaluation ({options.journey_variant})\n\n{table}\n"
        + "Per observation; off-route figures over the journeys that left their route.\n\n"
        + "95 % intervals, whole journeys drawn again with replacement (1000 draws):\n\n"
        + f"{intervals}\n"
        + markdown_table([{"key": k, "value": v} for k, v in meta.items()], [("key", "run"), ("value", "value")]),
        encoding="utf-8",
    )
    top = Path(options.out) / "report.json"
    top.write_text(
        json.dumps({"meta": meta, "journey": per_known, "photo": photo}, indent=2, default=str, allow_nan=False) + "\n",
        encoding="utf-8",
    )
    paths.update({"json": top, "summary": summary})
    return per_known, paths, table
