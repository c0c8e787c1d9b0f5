"""Ingest and training figures for a dataset in the shared format (default: ie-tower-dev).

Imports the whole manifest into a fresh SQLite file with the CLI's local mode
(``wayfinder import``), then trains with the default vocabulary size, and prints:
ingest throughput (images/s), training time, peak RSS, and stored bytes per image
(original bytes and features separately). Not a pass/fail test.

    python -m bench.ingest_train [--dataset DIR] [--keep DB_PATH] [--reuse DB_PATH] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

from bench.common import DATASET, add_json_argument, write_json


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DATASET)
    parser.add_argument("--keep", type=Path, help="write the database here instead of a temporary file")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument(
        "--reuse", type=Path, help="skip the import: train again on this database (written by an earlier --keep run)"
    )
    add_json_argument(parser)
    args = parser.parse_args(argv)

    workdir = Path(tempfile.mkdtemp(prefix="wayfinder-bench-"))
    db_path = args.reuse or args.keep or workdir / "bench.db"
    os.environ["WAYFINDER_DATABASE_URL"] = f"sqlite:///{db_path}"

    from sqlalchemy import func, select

    from app.cli import main as cli_main
    from app.config import Settings
    from app.db import create_engine_from_settings, create_session_factory
    from app.evaluation.manifest import read_manifest
    from app.models import Image, ImageFeatures, MapIndexRecord, Vocabulary
    from app.runtime import limit_numpy_blas
    from app.services.images import feature_config
    from app.services.training import train_building

    manifest = args.dataset / "manifest.csv"
    rows = read_manifest(manifest)
    ingest_s = None
    if args.reuse is None:
        started = time.perf_counter()
        code = cli_main(
            ["import", "bench", str(manifest), "--graph", str(args.dataset / "graph.json"), "--batch", str(args.batch)]
        )
        ingest_s = time.perf_counter() - started
        if code != 0:
            print(f"import failed with exit code {code}", file=sys.stderr)
            return code
    rss_after_ingest = peak_rss_mb()

    settings = Settings()
    # As the server and the CLI do (the import above already did, but not with --reuse).
    limit_numpy_blas(settings.numpy_blas_threads)
    engine = create_engine_from_settings(settings)
    session_factory = create_session_factory(engine)
    with session_factory() as session:
        building_id = session.scalar(select(Image.building_id).limit(1))
    started = time.perf_counter()
    result, _ = train_building(session_factory, settings, building_id)
    train_s = time.perf_counter() - started
    rss_after_train = peak_rss_mb()

    with session_factory() as session:
        n, original, width, height = session.execute(
            select(
                func.count(Image.id),
                func.sum(func.length(Image.content)),
                func.avg(Image.width),
                func.avg(Image.height),
            )
        ).one()
        kp, desc, n_kp = session.execute(
            select(
                func.sum(func.length(ImageFeatures.keypoints)),
                func.sum(func.length(ImageFeatures.descriptors)),
                func.sum(ImageFeatures.n_keypoints),
            )
        ).one()
        index_bytes = session.scalar(select(func.sum(func.length(MapIndexRecord.blob))))
        vocab_bytes = session.scalar(select(func.sum(func.length(Vocabulary.centroids))))
    engine.dispose()
    db_bytes = sum(p.stat().st_size for p in db_path.parent.glob(db_path.name + "*"))

    print(
        f"dataset: {args.dataset} ({len(rows)} manifest rows, {n} images stored, "
        f"mean size {width:.0f}x{height:.0f}), feature_long_side={feature_config().long_side}, "
        f"cpus={os.cpu_count()}"
    )
    if ingest_s is not None:
        print(f"ingest: {ingest_s:.1f} s, {n / ingest_s:.1f} images/s (decode + SIFT + store, batch {args.batch})")
    print(f"training: {train_s:.1f} s, vocabulary {result.vocabulary_size} words, {result.n_descriptors} descriptors")
    print(f"peak RSS: {rss_after_ingest:.0f} MB after ingest, {rss_after_train:.0f} MB after training")
    print(
        f"stored bytes per image: original {original / n:,.0f}; features {(kp + desc) / n:,.0f} "
        f"(keypoints {kp / n:,.0f} + descriptors {desc / n:,.0f}; {n_kp / n:.0f} keypoints/image)"
    )
    print(
        f"index blob {index_bytes:,} bytes ({index_bytes / n:,.0f}/image); vocabulary {vocab_bytes:,} bytes; "
        f"database files {db_bytes:,} bytes ({db_bytes / n:,.0f}/image)"
    )
    write_json(
        args.json,
        "ingest_train",
        {
            "dataset": str(args.dataset),
            "manifest_rows": len(rows),
            "images": n,
            "mean_width": width,
            "mean_height": height,
            "feature_long_side": feature_config().long_side,
            "ingest_s": ingest_s,
            "ingest_images_per_s": n / ingest_s if ingest_s else None,
            "batch": args.batch,
            "train_s": train_s,
            "vocabulary_size": result.vocabulary_size,
            "descriptors": result.n_descriptors,
            "peak_rss_after_ingest_mb": rss_after_ingest,
            "peak_rss_after_train_mb": rss_after_train,
            "original_bytes_per_image": original / n,
            "feature_bytes_per_image": (kp + desc) / n,
            "keypoint_bytes_per_image": kp / n,
            "descriptor_bytes_per_image": desc / n,
            "keypoints_per_image": n_kp / n,
            "index_blob_bytes": index_bytes,
            "vocabulary_bytes": vocab_bytes,
            "database_bytes": db_bytes,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
