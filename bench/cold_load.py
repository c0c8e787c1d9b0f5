"""Cold load of one building's serving index: time and memory, as a replica pays them
on a building's first localize request (``IndexRegistry`` -> ``load_serving_index``).

Each repeat runs in a fresh Python process: the modules are imported first, then the
load alone is timed. The process's RSS growth, once the session and the blob it read
are released, is the memory the loaded building holds. The operating system's page cache stays warm across repeats
(this sandbox cannot drop it), so the first repeat is the nearest to a disk-cold load.

``--format 1`` times the older blob, which carries no keypoints or match codes and is
rebuilt from every image's stored SIFT (RootSIFT, PCA projection and packing per
image): the figure this format replaced. The child strips the blob inside its own
transaction and rolls it back: nothing is committed.

``--copy-from URL`` first copies the building from another database through the
archive export and import (the import recomputes the match codes), for example from
the SQLite file ``python -m bench.ingest_train --keep`` trained into a throwaway PostgreSQL.

    python -m bench.cold_load --database-url sqlite:////tmp/bench.db [--building 1]
        [--repeat 5] [--format 1|2] [--copy-from URL --copy-building 1] [--json PATH]
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
import statistics
import subprocess
import sys
import time

from bench.common import ROOT, add_json_argument, write_json


def rss_mb() -> float:
    """This process's resident set size now (Linux /proc), in MB."""
    with open("/proc/self/statm") as statm:
        resident_pages = int(statm.read().split()[1])
    return resident_pages * resource.getpagesize() / 1e6


def arrays_mb(index) -> float:
    """MB of the numpy arrays a ``MapIndex`` holds per row (keypoints, codes, words),
    plus centroids and the tf-idf matrix: the data, without allocator overhead."""
    per_row = sum(a.nbytes for rows in (index.keypoints, index.descriptors, index.words) for a in rows)
    inverted = index.inverted
    sparse = sum(
        m.data.nbytes + m.indices.nbytes + m.indptr.nbytes
        for m in (inverted.counts, inverted.by_image, inverted.by_word)
    )
    return (per_row + index.centroids.nbytes + sparse) / 1e6


def child(database_url: str, building_id: int, blob_format: int) -> dict:
    """One load in this (fresh) process; returns its figures."""
    from sqlalchemy import func, select, update

    from app.db import create_engine_from_url, create_session_factory
    from app.models import Building, MapIndexRecord
    from app.services.serving import load_serving_index
    from app.vision.map_index import MapIndex

    engine = create_engine_from_url(database_url)
    session_factory = create_session_factory(engine)
    with session_factory() as session:
        index_id = session.get(Building, building_id).serving_index_id
    with session_factory() as session:
        if blob_format == 1:
            # Inside this transaction only: it is rolled back below, never committed.
            stripped = MapIndex.without_matching(session.get(MapIndexRecord, index_id).blob)
            session.execute(update(MapIndexRecord).where(MapIndexRecord.id == index_id).values(blob=stripped))
            del stripped
            gc.collect()
        before = rss_mb()
        start = time.perf_counter()
        serving = load_serving_index(session, building_id, index_id)
        seconds = time.perf_counter() - start
        peak = rss_mb()
        blob_bytes = session.scalar(select(func.length(MapIndexRecord.blob)).where(MapIndexRecord.id == index_id))
        session.rollback()
    engine.dispose()
    gc.collect()
    index = serving.map_index
    return {
        "seconds": seconds,
        "rss_peak_growth_mb": peak - before,
        "rss_kept_mb": rss_mb() - before,
        "blob_mb": blob_bytes / 1e6,
        "arrays_mb": arrays_mb(index),
        "images": index.size,
        "descriptors": int(sum(w.shape[0] for w in index.words)),
        "vocabulary": int(index.quantizer.size),
        "version": serving.version,
        "fabmap": index.fabmap is not None,
    }


def copy_building(source_url: str, source_building: int, target_url: str) -> int:
    """Export ``source_building`` from ``source_url`` and import it into ``target_url``."""
    from app.config import Settings
    from app.db import create_engine_from_url, create_session_factory, migrate_to_head, session_scope
    from app.services.archive import export_building, import_building
    from app.services.serving import IndexRegistry

    migrate_to_head(target_url)
    source = create_engine_from_url(source_url)
    with create_session_factory(source)() as session:
        archive = export_building(session, source_building)
    source.dispose()
    settings = Settings(database_url=target_url, max_request_bytes=1 << 31)
    target = create_engine_from_url(target_url)
    with session_scope(create_session_factory(target)) as session:
        outcome = import_building(
            session, settings, IndexRegistry(), archive.data, name=f"cold-load copy {time.time():.0f}"
        )
    target.dispose()
    print(
        f"copied building {source_building} ({len(archive.data) / 1e6:.0f} MB archive) "
        f"to building {outcome.building_id}",
        file=sys.stderr,
    )
    return outcome.building_id


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--database-url", required=True)
    parser.add_argument("--building", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument(
        "--format",
        type=int,
        choices=(1, 2),
        default=2,
        dest="blob_format",
        help="2: the stored blob; 1: the same blob without keypoints and codes",
    )
    parser.add_argument("--copy-from", help="database URL to copy the building from first")
    parser.add_argument("--copy-building", type=int, default=1)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    add_json_argument(parser)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.database_url, args.building, args.blob_format)))
        return 0
    building = args.building
    if args.copy_from:
        building = copy_building(args.copy_from, args.copy_building, args.database_url)
    runs = []
    for _ in range(args.repeat):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "bench.cold_load",
                "--child",
                "--database-url",
                args.database_url,
                "--building",
                str(building),
                "--format",
                str(args.blob_format),
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        )
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    seconds = [r["seconds"] for r in runs]
    first = runs[0]
    print(
        f"building {building}: {first['images']} images, {first['descriptors']} descriptors, "
        f"{first['vocabulary']} words, FAB-MAP {'on' if first['fabmap'] else 'off'}, index version "
        f"{first['version']}, blob {first['blob_mb']:.1f} MB (format {args.blob_format})"
    )
    print(
        f"load s: first {seconds[0]:.3f}  median {statistics.median(seconds):.3f}  "
        f"min {min(seconds):.3f}  max {max(seconds):.3f}  ({len(runs)} fresh processes)"
    )
    print(
        f"RSS MB held by the loaded building: median {statistics.median(r['rss_kept_mb'] for r in runs):.0f} "
        f"(growth at the end of the load, with the blob still read: "
        f"{statistics.median(r['rss_peak_growth_mb'] for r in runs):.0f}); its arrays: {first['arrays_mb']:.0f}"
    )
    write_json(
        args.json,
        "cold_load",
        {
            "building": building,
            "format": args.blob_format,
            **{
                k: first[k]
                for k in ("images", "descriptors", "vocabulary", "version", "fabmap", "blob_mb", "arrays_mb")
            },
            "load_first_s": seconds[0],
            "load_median_s": statistics.median(seconds),
            "load_min_s": min(seconds),
            "load_max_s": max(seconds),
            "rss_kept_median_mb": statistics.median(r["rss_kept_mb"] for r in runs),
            "rss_peak_growth_median_mb": statistics.median(r["rss_peak_growth_mb"] for r in runs),
            "runs": runs,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
