"""Incremental map updates on ie-tower-dev: accuracy and time against a full retraining.

    python -m experiments.incremental [--manifest ../shared/datasets/ie-tower-dev/manifest.csv]
                                [--vocabulary-size 10000] [--limit N] [--eval-base] [--out FILE.json]

One temporary SQLite building (the in-process machinery of ``app.evaluation.runner``):

1. ingest the *base* half of the stride gallery and train fully (vocabulary of
   ``--vocabulary-size`` words);
2. ingest the *added* half and run the incremental training (no k-means; timed);
3. answer the stride queries (``split=query``) with the incremental index;
4. train fully on the whole gallery (same vocabulary size; timed) and answer again.

The split brings new views, not frames between known ones: a place filmed in several
walks keeps its first walk (in name order, and every second one after) in the base and
gets the others added; a place filmed in one walk keeps the first half of the walk's
frames (by frame number) and gets the second half added, so the added images show the
rest of the walk. Every place is in the base, so the comparison is about how well the
half-trained vocabulary, tree and calibration serve the added views.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from app.db import session_scope
from app.evaluation.manifest import ManifestRow, read_manifest
from app.evaluation.metrics import summarize
from app.evaluation.protocols import PROTOCOLS
from app.evaluation.runner import InProcess, _floors, to_answer
from app.schemas.graph import GraphIn
from app.services import buildings, graph, images
from app.services.buildings import retrain_advice
from app.services.localization import load_graph, parse_tests
from app.services.training import train_building, update_building
from app.vision import bow
from bench.common import DATASET

DEFAULT_MANIFEST = DATASET / "manifest.csv"
KEYS = (
    "place_top1",
    "place_top5",
    "floor_top1",
    "share_localized",
    "precision_when_localized",
    "wrong_localized_share",
)


def split_halves(gallery: list[ManifestRow]) -> tuple[list[ManifestRow], list[ManifestRow]]:
    """(base, added); see the module docstring."""
    by_tag: dict[str, dict[str, list[ManifestRow]]] = defaultdict(lambda: defaultdict(list))
    for row in gallery:
        by_tag[row.tag][row.walk or ""].append(row)
    base: list[ManifestRow] = []
    added: list[ManifestRow] = []
    for tag in sorted(by_tag):
        walks = sorted(by_tag[tag])
        if len(walks) > 1:
            for i, walk in enumerate(walks):
                (base if i % 2 == 0 else added).extend(by_tag[tag][walk])
        else:
            rows = sorted(by_tag[tag][walks[0]], key=lambda r: r.frame or 0)
            half = (len(rows) + 1) // 2
            base.extend(rows[:half])
            added.extend(rows[half:])
    return base, added


def ingest(backend: InProcess, rows: list[ManifestRow]) -> float:
    started = time.perf_counter()
    workers = max(1, backend.settings.cpu_workers)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for part in images.walk_batches(rows, backend.batch, lambda row: row.frame):
            items = [images.IngestItem(str(r.path), r.path.read_bytes(), r.tag, r.walk, r.frame) for r in part]
            with session_scope(backend.session_factory) as session:
                images.ingest(session, backend.settings, backend.building_id, items, map_fn=pool.map)
    return time.perf_counter() - started


def evaluate(backend: InProcess, serving, questions, floor_of) -> dict:
    backend.serving = serving
    backend._views.clear()  # the cached views were encoded with another index's words
    chosen = parse_tests(None, 1)
    answers = []
    started = time.perf_counter()
    for q in questions:
        body = backend.ask(q.rows, [chosen])[0]
        answers.append(to_answer(q.current, body, floor_of))
    metrics = summarize(answers)["metrics"]
    return {
        "questions": len(answers),
        "seconds": round(time.perf_counter() - started, 1),
        **{k: metrics.get(k) for k in KEYS},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--manifest", type=Path, default=DEFAULT_MANIFEST)
    parser.add_argument("--graph", type=Path, default=None, help="default: graph.json beside the manifest")
    parser.add_argument("--vocabulary-size", type=int, default=10000)
    parser.add_argument("--limit", type=int, default=None, help="ask at most this many queries (evenly spread)")
    parser.add_argument("--eval-base", action="store_true", help="also answer with the base-half index")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)

    rows = read_manifest(args.manifest)
    split = PROTOCOLS["stride"](rows, sequence=1)
    questions = split.questions
    if args.limit is not None and args.limit < len(questions):
        step = len(questions) / args.limit
        questions = [questions[int(i * step)] for i in range(args.limit)]
    graph_path = args.graph or args.manifest.parent / "graph.json"
    graph_doc = json.loads(graph_path.read_text(encoding="utf-8"))
    floor_of = _floors(graph_doc, rows)
    base_rows, added_rows = split_halves(split.gallery)
    report: dict = {
        "manifest": str(args.manifest),
        "vocabulary_size": args.vocabulary_size,
        "gallery": len(split.gallery),
        "base_images": len(base_rows),
        "added_images": len(added_rows),
        "split": "multi-walk places: alternate walks; single-walk places: first/second half of frames",
        "questions": len(questions),
    }
    print(json.dumps({k: report[k] for k in ("gallery", "base_images", "added_images", "questions")}), flush=True)

    backend = InProcess(progress=False)
    try:
        body = GraphIn.model_validate(graph_doc)
        with session_scope(backend.session_factory) as session:
            backend.building_id = buildings.create_building(session, "bench-incremental").id
            graph.replace_graph(
                session,
                backend.building_id,
                [graph.NodeSpec(n.tag, n.name, n.floor, n.x, n.y) for n in body.nodes],
                [graph.EdgeSpec(e.from_, e.to, e.steps, e.via, e.bidirectional) for e in body.edges],
            )
        with backend.session_factory() as session:
            backend.graph = load_graph(session, backend.building_id)
        b = backend.building_id

        report["ingest_base_s"] = round(ingest(backend, base_rows), 1)
        started = time.perf_counter()
        base_result, base_serving = train_building(backend.session_factory, backend.settings, b, args.vocabulary_size)
        report["full_train_base_s"] = round(time.perf_counter() - started, 1)
        print(json.dumps({"full_train_base_s": report["full_train_base_s"]}), flush=True)
        if args.eval_base:
            report["base_only"] = evaluate(backend, base_serving, questions, floor_of)
            print(json.dumps({"base_only": report["base_only"]}), flush=True)

        report["ingest_added_s"] = round(ingest(backend, added_rows), 1)
        started = time.perf_counter()
        inc_result, inc_serving = update_building(backend.session_factory, backend.settings, b, base=base_serving)
        report["incremental_s"] = round(time.perf_counter() - started, 2)
        report["incremental_result"] = inc_result.to_dict()
        index = inc_serving.map_index
        started = time.perf_counter()
        bow.InvertedIndex.from_word_lists(index.words, index.quantizer.size, index.inverted.config)
        report["tfidf_rebuild_s"] = round(time.perf_counter() - started, 3)
        advisable, advice, numbers = retrain_advice(index.config)
        report["advice"] = {"retrain_advisable": advisable, "advice": advice, "numbers": numbers}
        print(
            json.dumps(
                {
                    "incremental_s": report["incremental_s"],
                    "tfidf_rebuild_s": report["tfidf_rebuild_s"],
                    "advice": report["advice"],
                }
            ),
            flush=True,
        )
        report["incremental"] = evaluate(backend, inc_serving, questions, floor_of)
        print(json.dumps({"incremental": report["incremental"]}), flush=True)

        started = time.perf_counter()
        full_result, full_serving = train_building(backend.session_factory, backend.settings, b, args.vocabulary_size)
        report["full_train_all_s"] = round(time.perf_counter() - started, 1)
        report["full_result"] = full_result.to_dict()
        print(json.dumps({"full_train_all_s": report["full_train_all_s"]}), flush=True)
        report["full"] = evaluate(backend, full_serving, questions, floor_of)
        print(json.dumps({"full": report["full"]}), flush=True)
        report["gap_points"] = {
            k: (
                None
                if report["full"][k] is None or report["incremental"][k] is None
                else round(100 * (report["full"][k] - report["incremental"][k]), 2)
            )
            for k in KEYS
        }
    finally:
        backend.close()
    text = json.dumps(report, indent=2, default=str)
    print(text)
    if args.out:
        args.out.write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
