"""The journey filter's photo likelihood and status, swept on kept localize answers.

``cache``: builds a variant's map once (``runner.InProcess``, as ``wayfinder eval --protocol
journey``) and localizes every frame of the variant's pool, writing {frame path: localize
answer} to a JSON file (outside the repository), with the map's walk-probe confusions in its
``meta``. ``sweep``: replays seeded journeys (``make_journeys``, as the CLI) through
``app.services.journeys`` with those answers and confusions (``--names-only``: none), once per
``JourneyConfig`` of the grid (``--base field=value``, ``--grid field=v1,v2``), in seconds, and
prints the journey figures per config and ``--known`` value. Constants are chosen on seeds 1 to 3
of both variants; the reported figures are the CLI's on seed 0 (docs/decisions/0039, 0041, 0042).

    python -m experiments.journey_likelihood cache --variant heldout --out /tmp/jtune/heldout.json
    python -m experiments.journey_likelihood sweep --cache /tmp/jtune/heldout.json --variant heldout --seed 1 \
        --grid look_alike_share=0.5,1 --localized-at 0.9
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

from app.navigation.journey import JourneyConfig

#: As the README's commands: run from the repository root, the datasets beside it.
DATASET = Path("../shared/datasets/ie-tower-dev")


def _cache(args: argparse.Namespace) -> None:
    from app.db import session_scope
    from app.evaluation.journeys import frame_pool, journey_split
    from app.evaluation.manifest import read_manifest
    from app.evaluation.runner import InProcess
    from app.services import localization
    from app.services.serving import IndexRegistry

    rows = read_manifest(Path(args.manifest))
    gallery, frames = journey_split(rows, args.variant)
    graph_doc = json.loads(Path(args.graph).read_text(encoding="utf-8"))
    pool = frame_pool(frames)
    backend = InProcess(progress=not args.no_progress)
    answers: dict[str, Any] = {}
    try:
        started = time.perf_counter()
        backend.build(graph_doc, gallery, None)
        built = time.perf_counter() - started
        assert backend.building_id is not None and backend.serving is not None
        registry = IndexRegistry()
        registry.swap(backend.building_id, backend.serving)
        graphs = localization.GraphCache()
        for walks in pool.values():
            for walk in walks:
                for row in walk:
                    with session_scope(backend.session_factory) as session:
                        answers[str(row.path)] = localization.localize(
                            session,
                            backend.settings,
                            registry,
                            backend.building_id,
                            [(str(row.path), row.path.read_bytes())],
                            graphs=graphs,
                        )
        meta = {
            "variant": args.variant,
            "gallery": len(gallery),
            "frames": len(answers),
            "build_s": round(built, 1),
            "probe_confusions": backend.serving.map_index.calibration.get("probe_confusions"),
        }
    finally:
        backend.close()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "answers": answers}, default=str) + "\n", encoding="utf-8")
    print(f"{out}: {meta}")


def _models(base: list[str], grid: list[str]) -> list[dict[str, float]]:
    """Every combination of ``grid``'s ``key=v1,v2`` values over ``base``'s ``key=v``."""
    known = {f.name for f in fields(JourneyConfig)}
    fixed: dict[str, float] = {}
    for item in base:
        key, raw = item.split("=", 1)
        if key not in known:
            raise SystemExit(f"unknown JourneyConfig field {key!r}")
        fixed[key] = float(raw)
    axes: list[tuple[str, list[float]]] = []
    for item in grid:
        key, raw = item.split("=", 1)
        if key not in known:
            raise SystemExit(f"unknown JourneyConfig field {key!r}")
        axes.append((key, [float(v) for v in raw.split(",")]))
    combos = itertools.product(*(values for _, values in axes)) if axes else [()]
    return [{**fixed, **dict(zip((k for k, _ in axes), combo, strict=True))} for combo in combos]


def _cell(value: Any) -> str:
    return "-" if value is None else f"{value:.3f}"


def _sweep(args: argparse.Namespace) -> None:
    from app.db import session_scope
    from app.evaluation.journeys import frame_pool, journey_split, make_journeys
    from app.evaluation.manifest import read_manifest
    from app.evaluation.replay import KeptLocalize, Service, journey_figures, journey_graph, off_route, replay
    from app.evaluation.runner import InProcess, _floors
    from app.schemas.graph import GraphIn
    from app.services.buildings import create_building
    from app.services.graph import replace_graph, specs_of
    from app.services.serving import IndexRegistry

    kept = json.loads(Path(args.cache).read_text(encoding="utf-8"))
    # The map's walk-probe confusions, kept by ``cache`` (none in a cache made before they were).
    confusions = None if args.names_only else kept["meta"].get("probe_confusions")
    rows = read_manifest(Path(args.manifest))
    _, frames = journey_split(rows, args.variant)
    graph_doc = json.loads(Path(args.graph).read_text(encoding="utf-8"))
    journeys = make_journeys(
        journey_graph(graph_doc), frame_pool(frames), args.journeys, args.seed, 3, args.off_route_share
    )
    floor_of = _floors(graph_doc, rows)
    knowns = args.known.split(",")
    backend = InProcess(progress=False)
    try:
        with session_scope(backend.session_factory) as session:
            building = create_building(session, "sweep").id
            replace_graph(session, building, *specs_of(GraphIn.model_validate(graph_doc)))
        service = Service(backend.settings, backend.session_factory, building, IndexRegistry())
        columns = ["place_top1", "share_localized", "wrong_localized_share", "ece", "share_at_90", "precision_at_90"]
        print("| model | known | " + " | ".join(columns) + " | noticed2 | false alarms |")
        results = []
        for model in _models(args.base, args.grid):
            config = replace(JourneyConfig(), **model)
            for known in knowns:
                records, refused = replay(
                    service, journeys, known, floor_of, KeptLocalize(kept["answers"]), False, config, confusions
                )
                if refused:
                    print(f"refused: {refused[:3]}")
                answers = [r.answer for r in records]
                figures = {**journey_figures(answers), **off_route(records)}
                # "localized" from a higher belief, read off this replay (the belief does not depend on it).
                for at in args.localized_at:
                    said = [a for a in answers if a.status == "localized" and a.confidence >= at]
                    figures[f"localized_{at}"] = len(said) / len(answers)
                    figures[f"wrong_{at}"] = sum(not a.correct for a in said) / len(answers)
                results.append({"model": model, "known": known, **figures})
                extra = [k for at in args.localized_at for k in (f"localized_{at}", f"wrong_{at}")]
                cells = " | ".join(
                    _cell(figures.get(c)) for c in [*columns, "share_noticed_within", "false_alarm_share", *extra]
                )
                print(f"| {model} | {known} | {cells} |", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1, default=str) + "\n", encoding="utf-8")
    finally:
        backend.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.journey_likelihood", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    cache = commands.add_parser("cache", help="build the map once and keep every frame's localize answer")
    cache.add_argument("--variant", choices=("stride", "heldout"), required=True)
    cache.add_argument("--manifest", default=str(DATASET / "manifest.csv"))
    cache.add_argument("--graph", default=str(DATASET / "graph.json"))
    cache.add_argument("--out", required=True)
    cache.add_argument("--no-progress", action="store_true")
    sweep = commands.add_parser("sweep", help="replay journeys on kept answers with each JourneyConfig of a grid")
    sweep.add_argument("--cache", required=True)
    sweep.add_argument("--variant", choices=("stride", "heldout"), required=True)
    sweep.add_argument("--manifest", default=str(DATASET / "manifest.csv"))
    sweep.add_argument("--graph", default=str(DATASET / "graph.json"))
    sweep.add_argument("--seed", type=int, default=1)
    sweep.add_argument("--journeys", type=int, default=60)
    sweep.add_argument("--off-route-share", type=float, default=0.25)
    sweep.add_argument("--known", default="start,floor,none")
    sweep.add_argument("--base", action="append", default=[], help="JourneyConfig field=value, fixed")
    sweep.add_argument("--grid", action="append", default=[], help="JourneyConfig field=v1,v2,...: one axis")
    sweep.add_argument("--json", help="write every model's figures here")
    sweep.add_argument(
        "--names-only", action="store_true", help="look-alikes from the tag names alone, not the kept probe confusions"
    )
    sweep.add_argument(
        "--localized-at", type=float, action="append", default=[], help="also the figures of localized from here"
    )
    args = parser.parse_args(argv)
    if args.command == "cache":
        _cache(args)
    else:
        _sweep(args)


if __name__ == "__main__":
    main()
