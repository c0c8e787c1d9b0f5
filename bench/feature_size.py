"""Which long side to analyse photos at: extraction cost, keypoints and place top-1.

For each long side L, on the 1280x720 frames of a dataset in the shared format
(default: ie-tower-dev):

- time per frame of ``decode.decode_gray`` at ``max_long_side=L`` plus
  ``features.extract`` with ``FeatureConfig(long_side=L)``, run serially on a
  strided sample of frames (one thread, as one ingest worker sees it);
- median keypoints per image over the whole dataset;
- place top-1 on the stride split (``split == "gallery"`` is the map,
  ``split == "query"`` the questions) with ranking only (``tests=()``) and with
  the homography test, at k words (default 5000, the default vocabulary config
  otherwise).

``--describe-from-octave -1 0`` compares ``FeatureConfig.describe_from_octave`` at each size
(-1, the default, describes the fine keypoints in the upsampled octave, 0 from octave 0).

Features of every size are cached as ``<cache-dir>/size_<L>_octave<o>.pkl``
(``{"rows": manifest rows, "feats": [(keypoints (n, 2) float32, raw SIFT (n, 128) uint8)]}``)
so a second run only evaluates. Prints figures; asserts nothing about timing.

    python bench/feature_size.py [--sizes 480 640 800 960] [--describe-from-octave -1] [--k 5000]
                                 [--stage all|extract|eval]
"""

from __future__ import annotations

import argparse
import csv
import os
import pickle
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.vision import decode, features, localizer, ranking, vocabulary  # noqa: E402
from app.vision.map_index import ImageEntry, MapIndex  # noqa: E402


def extract_one(data: bytes, long_side: int, octave: int = -1) -> tuple[np.ndarray, np.ndarray]:
    gray = decode.decode_gray(data, decode.DecodeConfig(max_long_side=long_side))
    feats = features.extract(gray, features.FeatureConfig(long_side=long_side, describe_from_octave=octave))
    return feats.keypoints, feats.descriptors


def time_extraction(
    root: Path, rows: list[dict], long_side: int, n_frames: int, octave: int = -1
) -> tuple[float, float]:
    """Median wall ms and mean CPU ms per frame (decode + extract), serial, one OpenCV
    thread, over a strided sample. CPU time is the figure to trust on a loaded machine."""
    step = max(1, len(rows) // n_frames)
    sample = [(root / r["path"]).read_bytes() for r in rows[::step][:n_frames]]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        extract_one(sample[0], long_side, octave)  # warm-up
        wall, cpu = [], []
        for data in sample:
            started, started_cpu = time.perf_counter(), time.process_time()
            extract_one(data, long_side, octave)
            wall.append((time.perf_counter() - started) * 1000)
            cpu.append((time.process_time() - started_cpu) * 1000)
    finally:
        cv2.setNumThreads(threads)
    return float(np.median(wall)), float(np.mean(cpu))


def cached_features(root: Path, rows: list[dict], long_side: int, cache: Path, workers: int, octave: int = -1) -> list:
    if cache.exists():
        with cache.open("rb") as f:
            return pickle.load(f)["feats"]
    with ThreadPoolExecutor(workers) as pool:
        feats = list(pool.map(lambda r: extract_one((root / r["path"]).read_bytes(), long_side, octave), rows))
    with cache.open("wb") as f:
        pickle.dump({"rows": rows, "feats": feats}, f)
    return feats


def place_top1(rows: list[dict], feats: list, k: int) -> tuple[float, float, float]:
    """(ranking-only top-1, homography top-1, build seconds) on the stride split."""
    gallery = [i for i, r in enumerate(rows) if r["split"] == "gallery"]
    queries = [i for i, r in enumerate(rows) if r["split"] == "query"]
    entries = [
        ImageEntry(i, rows[i]["tag"], feats[i][0], feats[i][1], rows[i].get("walk"), int(rows[i].get("frame") or 0))
        for i in gallery
    ]
    started = time.perf_counter()
    index = MapIndex.build(entries, vocabulary.VocabularyConfig(size=k))
    build_s = time.perf_counter() - started
    cfg = localizer.LocalizerConfig()
    scores = []
    for tests in ((), ("homography",)):
        ok = 0
        for qi in queries:
            query = ranking.encode(index, feats[qi][0], feats[qi][1])
            ok += localizer.localize_view(index, query, tests, cfg, None).tag == rows[qi]["tag"]
        scores.append(ok / len(queries))
    return scores[0], scores[1], build_s


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dataset", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ie-tower-dev"
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[480, 640, 800, 960])
    parser.add_argument("--describe-from-octave", type=int, nargs="+", default=[-1], choices=(-1, 0))
    parser.add_argument("--k", type=int, default=5000)
    parser.add_argument("--cache-dir", type=Path, default=Path("/tmp/research"))
    parser.add_argument("--timing-frames", type=int, default=60)
    parser.add_argument("--workers", type=int, default=2, help="threads for the full extraction")
    parser.add_argument("--stage", choices=["all", "extract", "eval"], default="all")
    args = parser.parse_args()

    rows = list(csv.DictReader((args.dataset / "manifest.csv").open()))
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    print(f"dataset {args.dataset.name}: {len(rows)} images; load {os.getloadavg()[0]:.2f}", flush=True)
    print(
        "long_side octave  ms/frame(wall median, cpu mean)  keypoints/img(median)  top1_rank  top1_homography  build_s",
        flush=True,
    )
    for long_side, octave in [(size, o) for size in args.sizes for o in args.describe_from_octave]:
        timing = (float("nan"), float("nan"))
        if args.stage in ("all", "extract"):
            timing = time_extraction(args.dataset, rows, long_side, args.timing_frames, octave)
        feats = cached_features(
            args.dataset, rows, long_side, args.cache_dir / f"size_{long_side}_octave{octave}.pkl", args.workers, octave
        )
        keypoints = float(np.median([kp.shape[0] for kp, _ in feats]))
        rank = hom = build_s = float("nan")
        if args.stage in ("all", "eval"):
            rank, hom, build_s = place_top1(rows, feats, args.k)
        print(
            f"{long_side:9d} {octave:6d}  {timing[0]:8.1f} {timing[1]:8.1f}  {keypoints:21.0f}  {rank:9.3f}  {hom:15.3f}"
            f"  {build_s:7.1f}   (load {os.getloadavg()[0]:.2f})",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
