"""Vocabulary training time for 1M RootSIFT descriptors at k=10000, and quantization speed.

Descriptors: real RootSIFT from a feature cache when one is given and exists
(``{"feats": [(keypoints, raw SIFT (n, 128) uint8), ...]}``, as the research
scripts write), topped up to ``--n`` rows with jittered copies of real rows
(noise, clipped at 0, renormalised to unit L2 like RootSIFT); otherwise synthetic
clustered data on the positive orthant of the unit sphere. The script says which.

Prints, never asserts:

- training time of ``vocabulary.train`` with the chosen config (default
  ``VocabularyConfig(size=k)``), with the time of each iteration;
- optionally (``--old-loop``) the previous implementation, one faiss call per
  iteration with warm start, at its old settings (10 iterations, 64 per word);
- the full baseline: one faiss k-means, 20 iterations, every descriptor
  (``max_points_per_centroid=256``); skip it with ``--skip-baseline`` (~5 min);
- quantization throughput (descriptors/s), exact vs HNSW, as the service does it:
  one search per query image of ``--per-image`` descriptors, at k=5000 and k;
  HNSW build time, ms per image, and agreement with exact assignment.

    python -m bench.kmeans [--cache /tmp/research/ie-tower-dev_upright.pkl] [--n 1000000]
        [--k 10000] [--skip-baseline] [--old-loop] [--threads T] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import pickle
import time
from pathlib import Path

import faiss
import numpy as np

from app.vision import features, vocabulary
from bench.common import add_json_argument, write_json


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f}"


def real_descriptors(cache: Path, n: int, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    with cache.open("rb") as f:
        feats = pickle.load(f)["feats"]
    x = features.root_sift(np.concatenate([desc for _, desc in feats]))
    n_real = min(n, x.shape[0])
    x = x[rng.permutation(x.shape[0])[:n_real]]
    if n_real < n:
        extra = x[rng.integers(0, n_real, n - n_real)].copy()
        extra += rng.normal(scale=0.02, size=extra.shape).astype(np.float32)
        np.maximum(extra, 0, out=extra)
        extra /= np.maximum(np.linalg.norm(extra, axis=1, keepdims=True), 1e-7)
        x = np.concatenate([x, extra])
    return np.ascontiguousarray(x), f"real RootSIFT from {cache} ({n_real} rows) + {n - n_real} jittered copies"


def synthetic_descriptors(n: int, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    centres = np.abs(rng.normal(size=(20000, 128))).astype(np.float32)
    x = centres[rng.integers(0, centres.shape[0], n)]
    x += rng.normal(scale=0.3, size=x.shape).astype(np.float32)
    np.maximum(x, 0, out=x)
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-7)
    return np.ascontiguousarray(x), "synthetic clustered data (20000 centres, unit-norm, non-negative)"


def timed_train(x: np.ndarray, config: vocabulary.VocabularyConfig) -> tuple[np.ndarray, float, float, list[float]]:
    """Centroids, wall s, CPU s (all threads), and wall s per iteration."""
    stamps: list[float] = []
    started, started_cpu = time.perf_counter(), time.process_time()
    centroids = vocabulary.train(x, config, lambda f: stamps.append(time.perf_counter()))
    total, cpu = time.perf_counter() - started, time.process_time() - started_cpu
    per_iteration = list(np.diff([started, *stamps])) if stamps else []
    return centroids, total, cpu, per_iteration


def old_loop_train(x: np.ndarray, k: int, iterations: int, per_centroid: int, seed: int) -> float:
    """The previous ``vocabulary.train``: faiss.Kmeans(niter=1) called once per iteration."""
    started = time.perf_counter()
    kmeans = faiss.Kmeans(x.shape[1], k, niter=1, seed=seed, max_points_per_centroid=per_centroid, verbose=False)
    centroids = None
    for _ in range(iterations):
        kmeans.train(x, init_centroids=centroids)
        centroids = kmeans.centroids.copy()
    return time.perf_counter() - started


def quantization(centroids: np.ndarray, queries: np.ndarray, per_image: int, ef_values: list[int]) -> list[dict]:
    """Prints, and returns as rows, exact and HNSW assignment speed at each efSearch."""
    k = centroids.shape[0]
    rows: list[dict] = []
    batches = [queries[i : i + per_image] for i in range(0, queries.shape[0], per_image)]
    exact = vocabulary.Quantizer(centroids)
    exact.assign(batches[0])  # warm-up
    started = time.perf_counter()
    truth = np.concatenate([exact.assign(b) for b in batches])
    dt = time.perf_counter() - started
    print(
        f"  k={k:5d} exact: {queries.shape[0] / dt:9.0f} desc/s, {dt / len(batches) * 1000:6.1f} ms/image "
        f"({per_image} desc)",
        flush=True,
    )
    rows.append(
        {
            "k": k,
            "search": "exact",
            "descriptors_per_s": queries.shape[0] / dt,
            "ms_per_image": dt / len(batches) * 1000,
        }
    )
    started = time.perf_counter()
    hnsw = vocabulary.Quantizer(centroids, hnsw=True)
    build = time.perf_counter() - started
    for ef in ef_values:
        hnsw._index.hnsw.efSearch = ef
        hnsw.assign(batches[0])
        started = time.perf_counter()
        words = np.concatenate([hnsw.assign(b) for b in batches])
        dt = time.perf_counter() - started
        print(
            f"  k={k:5d} HNSW M=32 efSearch={ef:3d}: {queries.shape[0] / dt:9.0f} desc/s, "
            f"{dt / len(batches) * 1000:6.1f} ms/image, agreement with exact {np.mean(words == truth) * 100:.2f}%"
            f" (build {build:.1f}s)",
            flush=True,
        )
        rows.append(
            {
                "k": k,
                "search": f"hnsw_ef{ef}",
                "descriptors_per_s": queries.shape[0] / dt,
                "ms_per_image": dt / len(batches) * 1000,
                "agreement_with_exact": float(np.mean(words == truth)),
                "hnsw_build_s": build,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=Path("/tmp/research/ie-tower-dev_upright.pkl"))
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--k", type=int, default=10000)
    parser.add_argument("--iterations", type=int, help="override the default config's iterations")
    parser.add_argument("--max-points-per-centroid", type=int, help="override the default config's sampling")
    parser.add_argument("--skip-baseline", action="store_true", help="skip the ~5 min full 20-iteration k-means")
    parser.add_argument("--old-loop", action="store_true", help="also time the previous implementation")
    parser.add_argument("--skip-quantization", action="store_true")
    parser.add_argument("--per-image", type=int, default=500)
    parser.add_argument("--queries", type=int, default=50_000)
    parser.add_argument("--ef", type=int, nargs="+", default=[32, 64, 128])
    parser.add_argument("--threads", type=int, help="faiss OpenMP threads (default: faiss's, one per core)")
    add_json_argument(parser)
    args = parser.parse_args(argv)

    if args.threads:
        faiss.omp_set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    if args.cache and args.cache.exists():
        x, source = real_descriptors(args.cache, args.n, rng)
    else:
        x, source = synthetic_descriptors(args.n, rng)
    print(f"{x.shape[0]} x {x.shape[1]} float32 descriptors: {source}", flush=True)
    print(
        f"faiss {faiss.__version__}, {faiss.omp_get_max_threads()} threads, {os.cpu_count()} cores; {load()}",
        flush=True,
    )

    overrides = {}
    if args.iterations is not None:
        overrides["iterations"] = args.iterations
    if args.max_points_per_centroid is not None:
        overrides["max_points_per_centroid"] = args.max_points_per_centroid
    config = vocabulary.VocabularyConfig(size=args.k, **overrides)
    centroids, total, cpu, per_iteration = timed_train(x, config)
    sample = min(x.shape[0], config.size * config.max_points_per_centroid)
    print(
        f"chosen config {config.to_dict()}: sample {sample} rows, training {total:.1f}s "
        f"(iterations: {', '.join(f'{t:.1f}' for t in per_iteration)} s); {load()}",
        flush=True,
    )
    figures: dict = {
        "descriptors": source,
        "rows": int(x.shape[0]),
        "faiss_threads": faiss.omp_get_max_threads(),
        "config": config.to_dict(),
        "sample_rows": sample,
        "train_s": total,
        "train_cpu_s": cpu,
        "iteration_s": [float(t) for t in per_iteration],
    }

    if args.old_loop:
        old = old_loop_train(x, args.k, 10, 64, config.seed)
        print(
            f"previous implementation (faiss niter=1 per call, 10 iterations, 64 per word): {old:.1f}s; {load()}",
            flush=True,
        )
        figures["old_loop_train_s"] = old
    if not args.skip_baseline:
        started = time.perf_counter()
        baseline = faiss.Kmeans(x.shape[1], args.k, niter=20, seed=config.seed, max_points_per_centroid=256)
        baseline.train(x)
        figures["baseline_train_s"] = time.perf_counter() - started
        print(
            f"baseline full faiss k-means (20 iterations, {min(x.shape[0], args.k * 256)} rows): "
            f"{figures['baseline_train_s']:.1f}s; {load()}",
            flush=True,
        )

    if not args.skip_quantization:
        queries = x[rng.choice(x.shape[0], min(args.queries, x.shape[0]), replace=False)]
        print(f"quantization of {queries.shape[0]} descriptors, one search per image:", flush=True)
        small, _, _, _ = timed_train(x, vocabulary.VocabularyConfig(size=5000, **overrides))
        figures["quantization"] = [
            row for c in (small, centroids) for row in quantization(c, queries, args.per_image, args.ef)
        ]
        started = time.perf_counter()
        vocabulary.Quantizer(centroids).assign(x)
        dt = time.perf_counter() - started
        figures["assign_all_rows_s"] = dt
        print(
            f"  k={args.k} exact, all {x.shape[0]} rows in one call (training's word assignment): "
            f"{dt:.1f}s, {x.shape[0] / dt:.0f} desc/s; {load()}",
            flush=True,
        )
    write_json(args.json, "kmeans", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
