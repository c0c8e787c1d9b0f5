"""Key-frame selection (GIST) on or off: place accuracy of the query split and index size.

On a dataset in the shared format (default ``ie-tower-dev``) each gallery walk's frames,
in ``frame`` order, play a walk-through video. "all" maps every gallery frame (the
stride split's usual map); "t=X" maps only the key frames ``app.vision.keyframes``
keeps at threshold X (GIST distance to the last key frame > X, on unit-length GIST).
Each map is trained and the query split (``split=query``) is localized against it
with every single-view test (homography, query expansion, graph), as
``POST /localize`` does.

To stay bounded on a loaded 2-core machine:

- SIFT of every gallery frame is extracted once (one ``services.images.ingest`` into a
  source building); each variant's building gets copies of the kept rows in SQL, so
  only training is repeated;
- the vocabulary is ``--vocabulary-size`` words (default 2000, not the 10000 the
  service would choose for ~650k descriptors), so absolute accuracy is a little below
  the README's figures; the comparison between variants uses the same size;
- GIST is computed on the JPEG decoded at half size (640x360,
  ``cv2.IMREAD_REDUCED_GRAYSCALE_2``): GIST analyses a 128-px square anyway;
- query SIFT is extracted once and re-encoded against each variant's vocabulary.

Figures: ``images`` mapped, ``image_bytes`` (stored originals), ``feature_bytes``
(stored keypoints and descriptors), ``index_blob_bytes`` (the trained index), place
top-1 (the first candidate), the share answered ``localized`` and its precision, and
the share of queries localized at the right place. Not a pass/fail test.

    python bench/keyframes_eval.py [--dataset DIR] [--thresholds 0.25,0.5,0.6,0.7]
        [--vocabulary-size 2000] [--limit N] [--out bench-out/keyframes.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dataset", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ie-tower-dev"
    )
    parser.add_argument("--thresholds", default="0.25,0.5,0.6,0.7")
    parser.add_argument("--vocabulary-size", type=int, default=2000)
    parser.add_argument("--limit", type=int, default=None, help="ask at most N queries (evenly spaced)")
    parser.add_argument("--out", type=Path, default=Path("bench-out/keyframes.json"))
    args = parser.parse_args()
    thresholds = [float(t) for t in args.thresholds.split(",") if t.strip()]

    from sqlalchemy import func, select, text

    from app.config import Settings
    from app.db import create_engine_from_url, create_session_factory, migrate_to_head, session_scope
    from app.evaluation.manifest import read_manifest
    from app.models import Image, ImageFeatures, MapIndexRecord
    from app.schemas.graph import GraphIn
    from app.services import buildings, graph, images
    from app.services.localization import View, answer, load_graph, parse_tests
    from app.services.training import train_building
    from app.threads import limit_numpy_blas
    from app.vision import decode, features, gist, keyframes, ranking

    started = time.perf_counter()
    rows = read_manifest(args.dataset / "manifest.csv")
    gallery = [r for r in rows if r.split == "gallery"]
    queries = [r for r in rows if r.split == "query"]
    if args.limit and args.limit < len(queries):
        step = len(queries) / args.limit
        queries = [queries[int(i * step)] for i in range(args.limit)]
    graph_doc = GraphIn.model_validate(json.loads((args.dataset / "graph.json").read_text()))
    node_specs = [graph.NodeSpec(n.tag, n.name, n.floor, n.x, n.y) for n in graph_doc.nodes]
    edge_specs = [graph.EdgeSpec(e.from_, e.to, e.steps, e.via, e.bidirectional) for e in graph_doc.edges]

    folder = Path(tempfile.mkdtemp(prefix="wayfinder-keyframes-"))
    url = f"sqlite:///{folder / 'bench.db'}"
    settings = Settings(database_url=url)
    limit_numpy_blas(settings.numpy_blas_threads)  # it trains here, as the server would
    migrate_to_head(url)
    engine = create_engine_from_url(url)
    factory = create_session_factory(engine)

    def new_building(name: str) -> int:
        with session_scope(factory) as session:
            building_id = buildings.create_building(session, name).id
            graph.replace_graph(session, building_id, node_specs, edge_specs)
        return building_id

    # 1. SIFT of every gallery frame, once.
    source = new_building("source")
    clock = time.perf_counter()
    with ThreadPoolExecutor(max_workers=2) as pool:
        for part in images.walk_batches(gallery, 16, lambda r: r.frame):
            items = [images.IngestItem(str(r.path), r.path.read_bytes(), r.tag, r.walk, r.frame) for r in part]
            with session_scope(factory) as session:
                images.ingest(session, settings, source, items, map_fn=pool.map)
    print(f"ingested {len(gallery)} gallery frames in {time.perf_counter() - clock:.0f}s", file=sys.stderr)
    with factory() as session:
        id_of = dict(session.execute(select(Image.sha256, Image.id).where(Image.building_id == source)).all())
    image_id = {r.path: id_of[images.sha256_hex(r.path.read_bytes())] for r in gallery}

    # 2. GIST of every gallery frame; each walk's consecutive distances.
    clock = time.perf_counter()
    descriptor = {r.path: gist.gist(cv2.imread(str(r.path), cv2.IMREAD_REDUCED_GRAYSCALE_2)) for r in gallery}
    walks: dict[str, list] = defaultdict(list)
    for r in gallery:
        walks[r.walk or str(r.path)].append(r)
    for walk_rows in walks.values():
        walk_rows.sort(key=lambda r: (r.frame or 0, r.line))
    steps = [
        float(np.linalg.norm(descriptor[a.path] - descriptor[b.path]))
        for walk_rows in walks.values()
        for a, b in zip(walk_rows, walk_rows[1:])
    ]
    print(
        f"GIST of {len(gallery)} frames in {time.perf_counter() - clock:.0f}s; consecutive distance "
        f"median {statistics.median(steps):.3f}",
        file=sys.stderr,
    )

    def kept_rows(threshold: float | None) -> list:
        if threshold is None:
            return list(gallery)
        kept = []
        for walk_rows in walks.values():
            indices = keyframes.select_keyframes(np.stack([descriptor[r.path] for r in walk_rows]), threshold)
            kept.extend(walk_rows[i] for i in indices.tolist())
        return kept

    # 3. Query SIFT once.
    long_side = settings.feature_long_side
    query_feats = []
    for r in queries:
        gray = decode.decode_gray(r.path.read_bytes(), decode.DecodeConfig(max_long_side=long_side))
        query_feats.append(features.extract(gray, images.feature_config(settings)))

    chosen = parse_tests(None, 1)
    variants: list[dict] = []
    for threshold in [None, *thresholds]:
        label = "all" if threshold is None else f"t={threshold:g}"
        kept = kept_rows(threshold)
        building_id = new_building(label)
        # Identical frames were stored once at ingest: map each stored image once.
        ids = list(dict.fromkeys(image_id[r.path] for r in kept))
        with session_scope(factory) as session:
            connection = session.connection()
            for start in range(0, len(ids), 500):
                chunk = ",".join(str(i) for i in ids[start : start + 500])
                connection.execute(
                    text(
                        'INSERT INTO images (building_id, node_id, walk, "order", content, content_type, width, '
                        "height, sha256, byte_size, created_at) "
                        'SELECT :b, new.id, i.walk, i."order", i.content, i.content_type, i.width, i.height, i.sha256, '
                        "i.byte_size, i.created_at FROM images i JOIN nodes old ON old.id = i.node_id "
                        f"JOIN nodes new ON new.building_id = :b AND new.tag = old.tag WHERE i.id IN ({chunk})"
                    ),
                    {"b": building_id},
                )
            connection.execute(
                text(
                    "INSERT INTO image_features (image_id, n_keypoints, keypoints, descriptors, analysed_width, "
                    "analysed_height, config) SELECT c.id, f.n_keypoints, f.keypoints, f.descriptors, f.analysed_width, "
                    "f.analysed_height, f.config FROM images c JOIN images s ON s.sha256 = c.sha256 AND s.building_id = :s "
                    "JOIN image_features f ON f.image_id = s.id WHERE c.building_id = :b"
                ),
                {"b": building_id, "s": source},
            )
        clock = time.perf_counter()
        result, serving = train_building(factory, settings, building_id, args.vocabulary_size)
        train_s = time.perf_counter() - clock
        with factory() as session:
            bldg_graph = load_graph(session, building_id)
            image_bytes, feature_bytes = session.execute(
                select(
                    func.sum(Image.byte_size),
                    func.sum(func.length(ImageFeatures.keypoints) + func.length(ImageFeatures.descriptors)),
                )
                .join(ImageFeatures, ImageFeatures.image_id == Image.id)
                .where(Image.building_id == building_id)
            ).one()
            blob_bytes = session.scalar(
                select(func.length(MapIndexRecord.blob)).where(MapIndexRecord.id == result.index_id)
            )
        clock = time.perf_counter()
        top1 = localized = localized_right = 0
        for r, feats in zip(queries, query_feats, strict=True):
            query = ranking.encode(serving.map_index, feats.keypoints, feats.descriptors)
            body = answer(serving, bldg_graph, settings, [View(len(feats), query, 0.0, 0.0)], chosen)
            first = body["candidates"][0]["tag"] if body["candidates"] else None
            top1 += first in r.accepted
            if body["status"] == "localized":
                localized += 1
                localized_right += body["tag"] in r.accepted
        n = len(queries)
        variant = {
            "variant": label,
            "threshold": threshold,
            "images": len(ids),
            "share_of_gallery": round(len(kept) / len(gallery), 4),
            "image_bytes": int(image_bytes or 0),
            "feature_bytes": int(feature_bytes or 0),
            "index_blob_bytes": int(blob_bytes or 0),
            "vocabulary_size": result.vocabulary_size,
            "queries": n,
            "place_top1": round(top1 / n, 4),
            "localized_share": round(localized / n, 4),
            "precision_when_localized": round(localized_right / localized, 4) if localized else None,
            "localized_correct_share": round(localized_right / n, 4),
            "train_s": round(train_s, 1),
            "query_s": round(time.perf_counter() - clock, 1),
        }
        variants.append(variant)
        print(json.dumps(variant), file=sys.stderr, flush=True)

    report = {
        "dataset": str(args.dataset),
        "gallery_frames": len(gallery),
        "walks": len(walks),
        "vocabulary_size": args.vocabulary_size,
        "tests": list(chosen),
        "consecutive_gist_distance": {
            "median": round(statistics.median(steps), 4),
            "p10": round(float(np.percentile(steps, 10)), 4),
            "p90": round(float(np.percentile(steps, 90)), 4),
            "share_above_0.25": round(float(np.mean(np.array(steps) > 0.25)), 4),
        },
        "variants": variants,
        "seconds": round(time.perf_counter() - started, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    header = (
        f"{'variant':<8} {'images':>6} {'top1':>6} {'loc':>6} {'prec':>6} {'loc_ok':>6} {'blob MB':>8} {'feat MB':>8}"
    )
    print(header)
    for v in variants:
        prec = "-" if v["precision_when_localized"] is None else f"{v['precision_when_localized']:.3f}"
        print(
            f"{v['variant']:<8} {v['images']:>6} {v['place_top1']:>6.3f} {v['localized_share']:>6.3f} {prec:>6} "
            f"{v['localized_correct_share']:>6.3f} {v['index_blob_bytes'] / 1e6:>8.2f} {v['feature_bytes'] / 1e6:>8.2f}"
        )
    print(f"wrote {args.out}")
    engine.dispose()
    import shutil

    shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
