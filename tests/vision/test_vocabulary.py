"""k-means and quantization against truth computed here: known cluster centres and
brute-force nearest centroids in numpy. Seeded and small (well under a second each)."""

from __future__ import annotations

import faiss
import numpy as np
import pytest

from app.vision import vocabulary
from app.vision.vocabulary import Quantizer, VocabularyConfig, choose_size, train


def clustered(n_clusters: int, per_cluster: int, spread: float = 0.05, seed: int = 0):
    """(n_clusters * per_cluster, 128) float32 points around unit-norm centres far apart
    (pairwise distance about sqrt(2)), and the (n_clusters, 128) centres."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_clusters, 128)).astype(np.float32)
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    labels = np.repeat(np.arange(n_clusters), per_cluster)
    noise = rng.normal(scale=spread / np.sqrt(128), size=(labels.size, 128)).astype(np.float32)
    points = centres[labels] + noise
    return points[rng.permutation(labels.size)].astype(np.float32), centres


def pairwise_sq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return ((a[:, None, :].astype(np.float64) - b[None, :, :]) ** 2).sum(axis=2)


def test_kmeans_recovers_well_separated_clusters():
    points, centres = clustered(n_clusters=8, per_cluster=300)
    # Over-complete, as a vocabulary is: random seeding then puts a seed in every cluster.
    centroids = train(points, VocabularyConfig(size=40, iterations=10, max_points_per_centroid=1000, seed=3))
    assert centroids.shape == (40, 128) and centroids.dtype == np.float32
    d = np.sqrt(pairwise_sq(centroids, centres))
    # Every centroid sits inside one true cluster (spread 0.05), none between clusters ...
    assert d.min(axis=1).max() < 0.1
    # ... and every true cluster is found.
    assert set(d.argmin(axis=1)) == set(range(8))


def test_kmeans_converges_to_cluster_means_when_seeds_cover_the_clusters():
    # Tight clusters with k = clusters. Random seeding covers all four clusters for
    # seed 0 (it misses one for seeds 1 and 4: a valid local optimum, as in faiss);
    # from there Lloyd's converges to the cluster means.
    points, centres = clustered(n_clusters=4, per_cluster=200, spread=0.01, seed=1)
    centroids = train(points, VocabularyConfig(size=4, iterations=5, max_points_per_centroid=1000, seed=0))
    d = np.sqrt(pairwise_sq(centroids, centres))
    assert set(d.argmin(axis=1)) == set(range(4))
    assert d.min(axis=1).max() < 0.005


def test_train_is_deterministic_for_a_seed_and_subsamples():
    points, _ = clustered(n_clusters=5, per_cluster=400)
    config = VocabularyConfig(size=20, iterations=3, max_points_per_centroid=10, seed=7)  # 200 of 2000 rows
    a, b = train(points, config), train(points, config)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(
        a, train(points, VocabularyConfig(size=20, iterations=3, max_points_per_centroid=10, seed=8))
    )


def test_train_caps_k_at_n_and_handles_empty_input():
    points, _ = clustered(n_clusters=2, per_cluster=5)
    assert train(points, VocabularyConfig(size=50, iterations=2)).shape == (10, 128)
    assert train(np.zeros((0, 128), np.float32), VocabularyConfig(size=50)).shape == (0, 128)
    assert train(points, VocabularyConfig(size=0)).shape == (0, 128)


def test_empty_clusters_are_split_not_left_empty():
    # 30 copies of 3 distinct points and k = 6: three seeds must be duplicates, and
    # the split keeps all six words in use near real data instead of stranded.
    base, _ = clustered(n_clusters=3, per_cluster=1, spread=0.0)
    points = np.repeat(base, 30, axis=0)
    centroids = train(points, VocabularyConfig(size=6, iterations=4, seed=0))
    assert np.isfinite(centroids).all()
    assert np.sqrt(pairwise_sq(centroids, base)).min(axis=1).max() < 0.01


def test_progress_is_monotone_and_reaches_one():
    points, _ = clustered(n_clusters=4, per_cluster=100)
    seen: list[float] = []
    train(points, VocabularyConfig(size=8, iterations=5), seen.append)
    assert len(seen) == 5 and seen == sorted(seen) and seen[-1] == 1.0
    assert all(0.0 <= f <= 1.0 for f in seen)
    for config, data in ((VocabularyConfig(size=8, iterations=0), points), (VocabularyConfig(size=8), points[:0])):
        seen = []
        train(data, config, seen.append)
        assert seen == [1.0]


def test_config_rejects_bad_values():
    with pytest.raises(ValueError):
        VocabularyConfig(max_points_per_centroid=0)
    with pytest.raises(ValueError):
        VocabularyConfig(iterations=-1)
    assert set(vocabulary.PRESETS) >= {"default", "thesis", "fast"}
    assert VocabularyConfig().to_dict()["size"] == 5000


@pytest.mark.parametrize("hnsw", [False, True])
def test_assign_matches_brute_force_nearest_centroid(hnsw):
    rng = np.random.default_rng(5)
    centroids = rng.normal(size=(300, 128)).astype(np.float32)
    queries = rng.normal(size=(500, 128)).astype(np.float32)
    words = Quantizer(centroids, hnsw=hnsw).assign(queries)
    truth = pairwise_sq(queries, centroids).argmin(axis=1)
    assert words.dtype == np.int32 and words.shape == (500,)
    if hnsw:  # approximate: the bar is 99% agreement
        assert (words == truth).mean() >= 0.99
    else:
        np.testing.assert_array_equal(words, truth)


def test_assign_through_the_graph_agrees_with_brute_force_on_clustered_descriptors():
    # Descriptors near their words, as SIFT is near its vocabulary: the approximate search
    # must give nearly every one the word brute force gives it, at the localizer's width.
    # (At this spread a beam of 1 or 2 agrees on only 80 or 95 %.)
    points, centres = clustered(n_clusters=400, per_cluster=5, spread=1.1, seed=3)
    quantizer = Quantizer(centres)
    truth = pairwise_sq(points, centres).argmin(axis=1)
    for ef_search in (16, 64):
        words = quantizer.assign(points, ef_search=ef_search)
        assert words.dtype == np.int32 and words.shape == (points.shape[0],)
        assert (words == truth).mean() >= 0.99, ef_search
    # The quantizer's own (exact) search is untouched by the graph beside it.
    np.testing.assert_array_equal(quantizer.assign(points), truth)


def test_assign_through_the_graph_is_repeatable_and_built_once_across_threads():
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(11)
    centroids = rng.normal(size=(2000, 128)).astype(np.float32)
    queries = rng.normal(size=(300, 128)).astype(np.float32)
    quantizer = Quantizer(centroids)
    with ThreadPoolExecutor(max_workers=4) as pool:  # four first requests at once
        results = list(pool.map(lambda _: quantizer.assign(queries, ef_search=16), range(4)))
    graph = quantizer._graph
    assert graph is not None and graph.ntotal == 2000
    quantizer.assign(queries, ef_search=16)
    assert quantizer._graph is graph
    for words in results[1:]:
        np.testing.assert_array_equal(words, results[0])
    # Another quantizer over the same words (a restarted server, a replica) builds the same
    # graph, and the builder's thread keeps its OpenMP thread count.
    threads = faiss.omp_get_max_threads()
    again = Quantizer(centroids)
    again.build_graph()
    assert faiss.omp_get_max_threads() == threads
    np.testing.assert_array_equal(
        faiss.vector_to_array(again._graph.hnsw.neighbors), faiss.vector_to_array(graph.hnsw.neighbors)
    )
    np.testing.assert_array_equal(again.assign(queries, ef_search=16), results[0])
    # A wider beam can only get closer to exact search on these hard, unclustered queries.
    truth = pairwise_sq(queries, centroids).argmin(axis=1)
    assert (quantizer.assign(queries, ef_search=256) == truth).mean() >= (results[0] == truth).mean()


def test_assign_through_the_graph_keeps_empty_in_empty_out_and_refuses_a_negative_width():
    q = Quantizer(np.eye(3, 128, dtype=np.float32))
    assert q.assign(np.zeros((0, 128), np.float32), ef_search=16).shape == (0,)
    np.testing.assert_array_equal(q.assign(np.eye(3, 128) * 0.9, ef_search=16), [0, 1, 2])
    empty = Quantizer(np.zeros((0, 128), np.float32))
    assert empty.assign(np.ones((3, 128), np.float32), ef_search=16).shape == (0,)
    with pytest.raises(ValueError, match="ef_search"):
        q.assign(np.eye(3, 128), ef_search=-1)


def test_assign_accepts_float64_and_uint8_like_input():
    centroids = np.eye(4, 128, dtype=np.float32)
    words = Quantizer(centroids).assign(np.eye(4, 128) * 0.9)  # float64, non-faiss dtype
    np.testing.assert_array_equal(words, [0, 1, 2, 3])


def test_assign_empty_in_empty_out():
    q = Quantizer(np.eye(3, 128, dtype=np.float32))
    out = q.assign(np.zeros((0, 128), np.float32))
    assert out.shape == (0,) and out.dtype == np.int32
    empty = Quantizer(np.zeros((0, 128), np.float32))
    assert empty.size == 0 and empty.assign(np.ones((3, 128), np.float32)).shape == (0,)


@pytest.mark.parametrize(
    "n, expected",
    [
        (-5, 0),
        (0, 0),
        (1, 1),  # fewer than 8 descriptors still gives one word
        (7, 1),
        (100, 12),  # at least 8 descriptors per word
        (40_000, 5_000),  # the floor of 5,000 once 8 per word allows it
        (300_000, 5_000),
        (420_000, 7_000),  # one word per 60 descriptors
        (600_000, 10_000),
        (10**9, 10_000),  # the ceiling
    ],
)
def test_choose_size_edges(n, expected):
    assert choose_size(n) == expected
