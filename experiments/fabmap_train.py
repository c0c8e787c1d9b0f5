"""FAB-MAP 1.0 training and query cost at building scale.

Synthesizes a building (or loads word-id lists from ``--words file.npy``, an object
array of (n_i,) int arrays, one per image, with ``--tags file.npy`` optional):
``--images`` mapped images in ``--tags-count`` places, about 600 distinct words per
image from a Zipf-like global distribution mixed with a per-place one, and reports
for each vocabulary size: tree build time, whole-fit time, peak traced memory and
max RSS, place-model build time, and query time per image for per-image and per-tag
places (with the sampled new place), plus top-1 place accuracy on fresh views.

    python -m experiments.fabmap_train --vocab 5000 10000
    python -m experiments.fabmap_train --vocab 2000 --check-exact
"""

from __future__ import annotations

import argparse
import resource
import time
import tracemalloc

import numpy as np

from app.vision import fabmap
from app.vision.fabmap import FabMap, FabMapConfig


def zipf_weights(n: int, s: float, rng: np.random.Generator) -> np.ndarray:
    w = 1.0 / np.arange(1, n + 1) ** s
    return rng.permutation(w / w.sum())


class Building:
    """Places with their own Zipf-weighted word subsets over a global Zipf background."""

    def __init__(self, n_words: int, n_places: int, seed: int, place_words: int = 500) -> None:
        rng = np.random.default_rng(seed)
        self.n_words = n_words
        self.global_p = zipf_weights(n_words, 1.0, rng)
        self.place_sets = [rng.choice(n_words, place_words, replace=False) for _ in range(n_places)]
        self.place_p = [zipf_weights(place_words, 0.8, rng) for _ in range(n_places)]

    def image(self, place: int, rng: np.random.Generator, n_place: int = 520, n_global: int = 520) -> np.ndarray:
        local = self.place_sets[place][rng.choice(len(self.place_p[place]), n_place, p=self.place_p[place])]
        background = rng.choice(self.n_words, n_global, p=self.global_p)
        return np.concatenate([local, background]).astype(np.int32)

    def images(self, places: np.ndarray, seed: int) -> list[np.ndarray]:
        rng = np.random.default_rng(seed)
        return [self.image(int(p), rng) for p in places]


def timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def run(n_words: int, args: argparse.Namespace) -> None:
    n_tags = args.tags_count
    tags = np.repeat(np.arange(n_tags), int(np.ceil(args.images / n_tags)))[: args.images]
    if args.words:
        words = list(np.load(args.words, allow_pickle=True))
        tags = np.load(args.tags, allow_pickle=True) if args.tags else np.arange(len(words))
        fresh, fresh_tags = words[: args.queries], tags[: args.queries]
        samples_words = words[:: max(1, len(words) // args.samples)][: args.samples]
    else:
        building = Building(n_words, n_tags, seed=1)
        words = building.images(tags, seed=2)
        fresh_tags = np.random.default_rng(3).choice(n_tags, args.queries)
        fresh = building.images(fresh_tags, seed=4)
        elsewhere = Building(n_words, args.samples, seed=5)
        samples_words = elsewhere.images(np.arange(args.samples), seed=6)
    distinct = np.mean([np.unique(w).size for w in words])
    config = FabMapConfig(candidate_k=args.candidate_k)

    x, t_obs = timed(fabmap.observations, words, n_words)
    samples = fabmap.observations(samples_words, n_words)
    co_pairs = None
    if args.count_pairs:
        xi = x.astype(np.int32)
        co_pairs = int((xi.T @ xi).nnz)

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    tree, t_tree = timed(fabmap.fit_chow_liu, x, config)
    _, tree_peak = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    model = FabMap(tree, config)
    _, t_samples = timed(model.set_samples, samples)
    _, t_img = timed(model.add_places, words)
    _, places_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    by_tag = FabMap(tree, config)
    by_tag.set_samples(samples)
    _, t_tag = timed(by_tag.add_places, words, list(tags))

    def bench_queries(m: FabMap, to_tag) -> tuple[float, float, float]:
        m.posterior(fresh[0])  # warm-up
        start = time.perf_counter()
        right, found = 0, 0
        for q, t in zip(fresh, fresh_tags):
            post = m.posterior(q)
            best = int(np.argmax(post[:-1]))
            right += to_tag(best) == t
            found += post[best] >= config.threshold
        per = (time.perf_counter() - start) / len(fresh)
        return per * 1000, right / len(fresh), found / len(fresh)

    q_img = bench_queries(model, lambda b: tags[b])
    q_tag = bench_queries(by_tag, lambda b: b)
    blob = by_tag.to_bytes()
    print(
        f"W={n_words}: {x.shape[0]} images, {distinct:.0f} distinct words/image, {n_tags} tags, "
        f"{samples.shape[0]} new-place samples, candidate_k={config.candidate_k}"
    )
    if co_pairs is not None:
        print(f"  nonzero co-occurrence entries (X.T @ X): {co_pairs:,} of {n_words**2:,}")
    print(
        f"  observations {t_obs:.2f} s; Chow-Liu tree {t_tree:.2f} s (total MI {tree.total_mi:.3f}, "
        f"{tree.n_components} component); tree traced peak {tree_peak / 2**20:.0f} MB"
    )
    print(
        f"  place models: per-image {t_img:.2f} s, per-tag {t_tag:.2f} s, samples {t_samples:.2f} s; "
        f"traced peak with places {places_peak / 2**20:.0f} MB; max RSS {rss_before / 1024:.0f} -> {rss_after / 1024:.0f} MB"
    )
    print(
        f"  query per-image places ({model.n_places}+{model.n_samples} samples): {q_img[0]:.1f} ms/query, "
        f"top-1 tag {q_img[1]:.3f}, posterior>=0.9 {q_img[2]:.3f}"
    )
    print(
        f"  query per-tag places ({by_tag.n_places}+{by_tag.n_samples} samples): {q_tag[0]:.1f} ms/query, "
        f"top-1 tag {q_tag[1]:.3f}, posterior>=0.9 {q_tag[2]:.3f}"
    )
    print(f"  per-tag model blob {len(blob) / 2**20:.1f} MB")
    if args.check_exact:
        exact, t_exact = timed(fabmap.fit_chow_liu, x, FabMapConfig(candidate_k=n_words - 1))
        print(
            f"  exact tree (all pairs as candidates) {t_exact:.2f} s, total MI {exact.total_mi:.6f} vs "
            f"top-{config.candidate_k} {tree.total_mi:.6f} (ratio {tree.total_mi / exact.total_mi:.6f}); "
            f"shared edges {_same_edges(exact, tree):.4f}"
        )


def _edges(tree: fabmap.ChowLiuTree) -> set:
    return {frozenset((q, int(p))) for q, p in enumerate(tree.parent) if p >= 0}


def _same_edges(a: fabmap.ChowLiuTree, b: fabmap.ChowLiuTree) -> float:
    ea, eb = _edges(a), _edges(b)
    return len(ea & eb) / max(1, len(ea))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vocab", type=int, nargs="+", default=[5000, 10000])
    parser.add_argument("--images", type=int, default=1500)
    parser.add_argument("--tags-count", type=int, default=300)
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--samples", type=int, default=250)
    parser.add_argument("--candidate-k", type=int, default=FabMapConfig().candidate_k)
    parser.add_argument("--words", help=".npy object array of word-id arrays (one per image)")
    parser.add_argument("--tags", help=".npy array of one tag per image (with --words)")
    parser.add_argument("--check-exact", action="store_true", help="also build the all-pairs tree and compare")
    parser.add_argument("--count-pairs", action="store_true", help="count nonzero X.T @ X entries (full product)")
    args = parser.parse_args()
    for n_words in args.vocab:
        run(n_words, args)


if __name__ == "__main__":
    main()
