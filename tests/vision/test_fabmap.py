"""FAB-MAP 1.0 against brute force on small seeded data."""

from __future__ import annotations

import itertools
import math
import threading

import numpy as np
import pytest
import scipy.sparse as sp

from app.vision import fabmap
from app.vision.fabmap import ChowLiuTree, FabMap, FabMapConfig

F64 = FabMapConfig(dtype="float64")


# -- brute-force references ---------------------------------------------------------


def brute_mi(x: np.ndarray) -> np.ndarray:
    """(W, W) empirical MI from explicit 2x2 joint tables."""
    n, w = x.shape
    mi = np.zeros((w, w))
    for i, j in itertools.combinations(range(w), 2):
        total = 0.0
        for a, b in itertools.product((0, 1), repeat=2):
            pab = np.mean((x[:, i] == a) & (x[:, j] == b))
            pa, pb = np.mean(x[:, i] == a), np.mean(x[:, j] == b)
            if pab > 0:
                total += pab * math.log(pab / (pa * pb))
        mi[i, j] = mi[j, i] = total
    return mi


def brute_max_spanning_weight(mi: np.ndarray) -> float:
    """Prim's algorithm, plain loops, on the complete graph."""
    w = mi.shape[0]
    in_tree = {0}
    total = 0.0
    while len(in_tree) < w:
        best = max((mi[u, v], v) for u in in_tree for v in range(w) if v not in in_tree)
        total += best[0]
        in_tree.add(best[1])
    return total


def tree_weight(parent: np.ndarray, mi: np.ndarray) -> float:
    return float(sum(mi[q, p] for q, p in enumerate(parent) if p >= 0))


def planted(n: int = 200, seed: int = 0) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """12 words: 1 copies 0, 3 negates 2, 5 copies 4, 7 follows 6 (10% flips each),
    the rest independent with varied rates."""
    rng = np.random.default_rng(seed)
    x = (rng.random((n, 12)) < rng.uniform(0.1, 0.6, 12)).astype(np.uint8)
    flip = lambda: rng.random(n) < 0.1  # noqa: E731
    x[:, 1] = x[:, 0] ^ flip()
    x[:, 3] = (1 - x[:, 2]) ^ flip()
    x[:, 5] = x[:, 4] ^ flip()
    x[:, 7] = x[:, 6] ^ flip()
    return x, [(0, 1), (2, 3), (4, 5), (6, 7)]


def brute_loglik(model: FabMap, words: np.ndarray, m: np.ndarray) -> float:
    """log p(Z | L) word by word with the paper's formulas, scalar arithmetic."""
    t, c = model.tree, model.config
    z = np.zeros(t.n_words, int)
    z[np.asarray(words)] = 1

    def p_z_given_e(zq: int, e: int) -> float:
        p = c.p_z_given_e if e else c.p_z_given_not_e
        return p if zq else 1 - p

    total = 0.0
    for q in range(t.n_words):
        zq = z[q]
        pz = t.marginal[q] if zq else 1 - t.marginal[q]
        pnz = 1 - pz
        lik = 0.0
        for e in (0, 1):
            pe = m[q] if e else 1 - m[q]
            if t.parent[q] < 0:
                term = p_z_given_e(zq, e)  # p(z_r | e_r)
            else:
                zp = z[t.parent[q]]
                p_cond = t.cond[q, zp, 1] if zq else t.cond[q, zp, 0]  # p(z_q | z_p)
                alpha = pz * p_z_given_e(1 - zq, e) * (1 - p_cond)
                beta = pnz * p_z_given_e(zq, e) * p_cond
                term = beta / (alpha + beta)
            lik += pe * term
        total += math.log(lik)
    return total


def separated(n_places: int = 8, per_place: int = 3, words_per_place: int = 12, seed: int = 1):
    """Places with disjoint characteristic words (80% detection, 1% noise)."""
    rng = np.random.default_rng(seed)
    w = n_places * words_per_place
    images, tags = [], []
    for p in range(n_places):
        own = np.arange(p * words_per_place, (p + 1) * words_per_place)
        for _ in range(per_place):
            keep = own[rng.random(own.size) < 0.8]
            noise = np.flatnonzero(rng.random(w) < 0.01)
            images.append(np.concatenate([keep, noise]))
            tags.append(f"p{p}")
    return images, tags, w


# -- Chow-Liu tree --------------------------------------------------------------------


def test_tree_matches_brute_force_spanning_tree() -> None:
    x, _ = planted()
    tree = fabmap.fit_chow_liu(sp.csr_matrix(x), F64)
    mi = brute_mi(x)
    assert tree.n_components == 1
    assert np.count_nonzero(tree.parent >= 0) == 11
    assert tree_weight(tree.parent, mi) == pytest.approx(brute_max_spanning_weight(mi), abs=1e-12)
    assert tree.total_mi == pytest.approx(tree_weight(tree.parent, mi), abs=1e-12)


def test_tree_recovers_planted_dependencies() -> None:
    x, pairs = planted()
    tree = fabmap.fit_chow_liu(sp.csr_matrix(x), F64)
    edges = {frozenset((q, int(p))) for q, p in enumerate(tree.parent) if p >= 0}
    for a, b in pairs:
        assert frozenset((a, b)) in edges


def test_tree_conditionals_are_smoothed_counts() -> None:
    x, _ = planted()
    tree = fabmap.fit_chow_liu(sp.csr_matrix(x), F64)
    n = x.shape[0]
    np.testing.assert_allclose(tree.marginal, (x.sum(0) + 1) / (n + 2))
    for q, p in enumerate(tree.parent):
        if p < 0:
            np.testing.assert_allclose(tree.cond[q, :, 1], tree.marginal[q])
            continue
        on = x[:, p] == 1
        assert tree.cond[q, 1, 1] == pytest.approx((x[on, q].sum() + 1) / (on.sum() + 2))
        assert tree.cond[q, 0, 1] == pytest.approx((x[~on, q].sum() + 1) / ((~on).sum() + 2))
    np.testing.assert_allclose(tree.cond.sum(axis=2), 1.0)


def test_mi_of_never_cooccurring_pair_is_counted() -> None:
    # Words 0 and 1 are mutually exclusive (never co-occur) and strongly dependent;
    # the tree must link them although their co-occurrence count is 0.
    rng = np.random.default_rng(3)
    x = (rng.random((300, 6)) < 0.3).astype(np.uint8)
    x[:, 0] = rng.random(300) < 0.5
    x[:, 1] = 1 - x[:, 0]
    x[rng.random(300) < 0.05, 1] = 0
    tree = fabmap.fit_chow_liu(sp.csr_matrix(x), F64)
    assert (tree.parent[0] == 1) or (tree.parent[1] == 0)


def test_small_candidate_k_still_gives_one_tree() -> None:
    # With 1 candidate per word the kept graph splits; Boruvka sweeps must join it.
    rng = np.random.default_rng(4)
    x = (rng.random((150, 30)) < rng.uniform(0.05, 0.5, 30)).astype(np.uint8)
    tree = fabmap.fit_chow_liu(sp.csr_matrix(x), FabMapConfig(candidate_k=1, block_elements=64))
    assert tree.n_components == 1
    mi = brute_mi(x)
    exact = brute_max_spanning_weight(mi)
    assert tree_weight(tree.parent, mi) <= exact + 1e-12
    assert tree_weight(tree.parent, mi) >= 0.5 * exact


def test_blocking_does_not_change_tree() -> None:
    x, _ = planted(seed=5)
    a = fabmap.fit_chow_liu(sp.csr_matrix(x), FabMapConfig(block_elements=12))
    b = fabmap.fit_chow_liu(sp.csr_matrix(x), FabMapConfig(block_elements=10_000))
    np.testing.assert_array_equal(a.parent, b.parent)


# -- observations and place models ------------------------------------------------------


def test_observations_binary_and_drops_out_of_range() -> None:
    x = fabmap.observations([np.array([3, 3, 1, -1, 9]), np.array([], np.int32)], 5)
    assert x.shape == (2, 5) and x.dtype == bool
    np.testing.assert_array_equal(x.toarray(), [[0, 1, 0, 1, 0], [0, 0, 0, 0, 0]])


def test_single_image_place_model_is_detector_update() -> None:
    x, _ = planted()
    model = FabMap.fit(sp.csr_matrix(x), F64)
    model.add_places([np.array([0, 1, 5])])
    pe = model.tree.marginal
    p1, p0 = 0.39, 0.005
    present = p1 * pe / (p1 * pe + p0 * (1 - pe))
    absent = (1 - p1) * pe / ((1 - p1) * pe + (1 - p0) * (1 - pe))
    expected = absent.copy()
    expected[[0, 1, 5]] = present[[0, 1, 5]]
    np.testing.assert_allclose(model.place_models[0], expected, rtol=1e-12)


def test_group_place_is_mean_of_members() -> None:
    x, _ = planted()
    model = FabMap.fit(sp.csr_matrix(x), F64)
    images = [np.array([0, 1]), np.array([0, 2]), np.array([4])]
    model.add_places(images, groups=["a", "a", "b"])
    single = FabMap.fit(sp.csr_matrix(x), F64)
    single.add_places(images)
    np.testing.assert_allclose(model.place_models[0], single.place_models[:2].mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(model.place_models[1], single.place_models[2], rtol=1e-12)
    np.testing.assert_array_equal(model.place_members, [2, 1])


def test_bayes_group_mode_is_sequential_update() -> None:
    x, _ = planted()
    cfg = FabMapConfig(dtype="float64", group_mode="bayes")
    model = FabMap.fit(sp.csr_matrix(x), cfg)
    model.add_places([np.array([0]), np.array([0, 3])], groups=["a", "a"])
    pe = model.tree.marginal.copy()
    m = pe.copy()
    for obs in ([0], [0, 3]):
        z = np.zeros(12, bool)
        z[obs] = True
        lik1 = np.where(z, 0.39, 0.61)
        lik0 = np.where(z, 0.005, 0.995)
        m = lik1 * m / (lik1 * m + lik0 * (1 - m))
    np.testing.assert_allclose(model.place_models[0], m, rtol=1e-10)


# -- likelihood and posterior -----------------------------------------------------------


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-9), ("float32", 1e-3)])
def test_fast_loglik_equals_brute_force(dtype: str, tol: float) -> None:
    x, _ = planted()
    model = FabMap.fit(sp.csr_matrix(x), FabMapConfig(dtype=dtype))
    rng = np.random.default_rng(7)
    places = [np.flatnonzero(row) for row in x[:6]]
    model.add_places(places)
    model.add_places(places[:4], groups=[0, 0, 1, 1])
    queries = [np.flatnonzero(rng.random(12) < 0.4) for _ in range(5)] + [np.zeros(0, np.int64), np.arange(12)]
    for words in queries:
        fast = model.log_likelihoods(words)
        brute = [brute_loglik(model, words, m.astype(np.float64)) for m in model.place_models]
        np.testing.assert_allclose(fast, brute, rtol=0, atol=tol)


def test_new_place_likelihoods_brute_force() -> None:
    x, _ = planted()
    samples = x[100:110]
    model = FabMap.fit(sp.csr_matrix(x), F64, samples=sp.csr_matrix(samples))
    words = np.array([0, 1, 6])
    per_sample = [brute_loglik(model, words, m) for m in model.sample_models]
    expected = math.log(np.mean(np.exp(per_sample)))
    assert model.new_place_log_likelihood(words) == pytest.approx(expected, abs=1e-9)
    mf = FabMap.fit(sp.csr_matrix(x), FabMapConfig(dtype="float64", new_place="mean_field"))
    assert mf.new_place_log_likelihood(words) == pytest.approx(brute_loglik(mf, words, mf.tree.marginal), abs=1e-9)


def test_posterior_normalised_with_prior() -> None:
    x, _ = planted()
    model = FabMap.fit(sp.csr_matrix(x), F64)
    model.add_places([np.flatnonzero(r) for r in x[:5]])
    words = np.flatnonzero(x[0])
    post = model.posterior(words)
    assert post.shape == (6,) and post.dtype == np.float64
    assert post.sum() == pytest.approx(1.0, abs=1e-12)
    joint = np.append(
        model.log_likelihoods(words) + np.log(0.9 / 5), model.new_place_log_likelihood(words) + np.log(0.1)
    )
    np.testing.assert_allclose(post, np.exp(joint) / np.exp(joint).sum(), rtol=1e-9)


@pytest.mark.parametrize("new_place", ["sampled", "mean_field"])
def test_known_place_found(new_place: str) -> None:
    images, tags, w = separated()
    train = fabmap.observations(images, w)
    # Samples from "elsewhere": generic images whose words follow no mapped place.
    rng = np.random.default_rng(11)
    samples = sp.csr_matrix(rng.random((30, w)) < 0.15)
    cfg = FabMapConfig(dtype="float64", new_place=new_place)
    model = FabMap.fit(train, cfg, samples=samples)
    model.add_places(images)
    for i in (0, 7, 20):
        match = model.localize(images[i])
        assert match.place == i and match.probability > 0.9
    by_tag = FabMap.fit(train, cfg, samples=samples)
    by_tag.add_places(images, groups=tags)
    fresh, _, _ = separated(seed=2)  # new views of the same places
    found = [by_tag.localize(f).place for f in fresh]
    assert sum(p == i // 3 for i, p in enumerate(found)) >= 0.9 * len(fresh)


@pytest.mark.parametrize("new_place", ["sampled", "mean_field"])
def test_unseen_place_goes_to_new_place(new_place: str) -> None:
    # A world of 16 places; the tree learns from all of it, the map holds places
    # 0-7 (one place per tag), the new-place samples are images of places 8-15 (the
    # paper's samples stand for the world's places that are not in the map). Fresh
    # views of places 8-15 must not be found in the map.
    images, tags, w = separated(n_places=16)
    world = fabmap.observations(images, w)
    label = np.array([int(t[1:]) for t in tags])
    model = FabMap.fit(world, FabMapConfig(new_place=new_place), samples=world[np.flatnonzero(label >= 8)])
    model.add_places(
        [im for im, place in zip(images, label) if place < 8], groups=[t for t, place in zip(tags, label) if place < 8]
    )
    fresh, fresh_tags, _ = separated(n_places=16, seed=2)
    unseen = [f for f, t in zip(fresh, fresh_tags) if int(t[1:]) >= 8]
    post = model.posteriors(unseen)
    assert np.all(np.abs(post.sum(axis=1) - 1) < 1e-9)
    not_found = [model.localize(f).place is None for f in unseen]
    assert np.mean(not_found) >= 0.75
    if new_place == "sampled":
        assert post[:, -1].mean() > 0.8
        assert np.mean(post[:, -1] == post.max(axis=1)) >= 0.8
    known = [f for f, t in zip(fresh, fresh_tags) if int(t[1:]) < 8]
    assert np.mean([model.localize(f).place == i // 3 for i, f in enumerate(known)]) >= 0.75


def test_serialization_round_trip() -> None:
    images, tags, w = separated()
    model = FabMap.fit(fabmap.observations(images, w), FabMapConfig(n_samples=5, p_new_place=0.2))
    model.add_places(images, groups=tags)
    model.add_places(images[:3])
    again = FabMap.from_bytes(model.to_bytes())
    assert again.config == model.config
    np.testing.assert_array_equal(again.tree.parent, model.tree.parent)
    for words in images[:5] + [np.zeros(0, np.int64)]:
        np.testing.assert_array_equal(again.posterior(words), model.posterior(words))
    with pytest.raises(ValueError):
        FabMap.from_bytes(b"not a blob")


def test_a_loaded_model_builds_its_dense_caches_on_first_use_only() -> None:
    images, tags, w = separated()
    model = FabMap.fit(fabmap.observations(images, w), FabMapConfig(n_samples=5, p_new_place=0.2))
    model.add_places(images)
    again = FabMap.from_bytes(model.to_bytes())
    assert again._places._cache is None and again._samples._cache is None
    # Size, members and serialisation need no caches.
    assert again.n_places == model.n_places and again.place_members.tolist() == model.place_members.tolist()
    assert again.to_bytes() == model.to_bytes() and again._places._cache is None
    # Removing and adding before the first query, then querying, equals doing it eagerly.
    for m in (model, again):
        m.remove_places([1])
        m.add_places(images[:2])
    assert again._places._cache is None
    results: list[np.ndarray] = []
    threads = [threading.Thread(target=lambda: results.append(again.posterior(images[0]))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4 and all(np.array_equal(r, model.posterior(images[0])) for r in results)
    np.testing.assert_array_equal(again.place_models, model.place_models)
    np.testing.assert_array_equal(again.sample_models, model.sample_models)


def test_incremental_add_remove_matches_scratch() -> None:
    images, tags, w = separated()
    train = fabmap.observations(images, w)
    base = FabMap.fit(train, F64)
    samples = base._samples.counts
    inc = FabMap(base.tree, F64)
    inc.set_samples(samples)
    inc.add_places(images[:10])
    inc.add_places(images[10:])
    inc.remove_places([2, 15])
    kept = [im for i, im in enumerate(images) if i not in (2, 15)]
    scratch = FabMap(base.tree, F64)
    scratch.set_samples(samples)
    scratch.add_places(kept)
    for words in images[:6]:
        np.testing.assert_allclose(inc.posterior(words), scratch.posterior(words), rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(inc.log_likelihoods(words), scratch.log_likelihoods(words), rtol=1e-12)


def test_refresh_marginals_matches_refit_with_same_tree() -> None:
    images, _, w = separated()
    x = fabmap.observations(images, w)
    model = FabMap.fit(x[:12], F64)
    model.add_places(images[:4])
    model.refresh_marginals(x)
    ref = FabMap(fabmap._tree_from_parents(x, model.tree.parent, np.asarray(x.sum(0)).ravel(), 1.0, 0.0), F64)
    ref.set_samples(model._samples.counts)
    ref.add_places(images[:4])
    np.testing.assert_allclose(model.tree.cond, ref.tree.cond)
    np.testing.assert_allclose(model.log_likelihoods(images[5]), ref.log_likelihoods(images[5]), rtol=1e-12)


# -- empty inputs -----------------------------------------------------------------------


def test_empty_inputs() -> None:
    assert fabmap.observations([], 4).shape == (0, 4)
    tree = fabmap.fit_chow_liu(sp.csr_matrix((0, 4)))
    assert isinstance(tree, ChowLiuTree)
    np.testing.assert_array_equal(tree.parent, [-1, -1, -1, -1])
    np.testing.assert_allclose(tree.marginal, 0.5)
    assert fabmap.fit_chow_liu(sp.csr_matrix((3, 0))).parent.shape == (0,)
    model = FabMap.fit(sp.csr_matrix((0, 4)))
    assert model.n_samples == 0 and model.n_places == 0
    assert model.log_likelihoods(np.array([1])).shape == (0,)
    np.testing.assert_array_equal(model.posterior(np.array([1])), [1.0])
    assert model.localize(np.array([1])).place is None
    assert model.add_places([]).shape == (0,)
    assert model.posteriors([]).shape == (0, 1)
    model.remove_places([])
    again = FabMap.from_bytes(model.to_bytes())
    np.testing.assert_array_equal(again.posterior(np.zeros(0, np.int64)), [1.0])


# -- mutation-audit additions -----------------------------------------------------------


def test_observations_drop_the_id_equal_to_n_words() -> None:
    # The off-by-one a quantizer would produce: id n_words is outside [0, n_words) and must
    # not become a column past the matrix's width.
    x = fabmap.observations([np.array([0, 5, 4])], 5)
    assert x.indices.tolist() == [0, 4]
    np.testing.assert_array_equal(x.toarray(), [[1, 0, 0, 0, 1]])


@pytest.mark.parametrize("seed", [4, 5])
def test_one_candidate_per_word_with_boruvka_is_exact(seed: int) -> None:
    """Each word's best partner and each component's best outgoing edge lie in the maximum
    spanning tree (cut property), so candidate_k=1 plus Boruvka must give the exact tree:
    a sweep that joined components by any other edge would lose mutual information."""
    rng = np.random.default_rng(seed)
    x = (rng.random((150, 30)) < rng.uniform(0.05, 0.5, 30)).astype(np.uint8)
    tree = fabmap.fit_chow_liu(sp.csr_matrix(x), FabMapConfig(candidate_k=1, block_elements=64))
    mi = brute_mi(x)
    assert tree.n_components == 1
    assert tree_weight(tree.parent, mi) == pytest.approx(brute_max_spanning_weight(mi), abs=1e-12)


def test_the_tree_is_rooted_at_the_most_frequent_word_with_parent_minus_one() -> None:
    # The documented deterministic root: FAB-MAP's per-word likelihoods depend on the
    # orientation, so a different root would change every posterior of a rebuilt map.
    x, _ = planted()
    tree = fabmap.fit_chow_liu(sp.csr_matrix(x), F64)
    roots = np.flatnonzero(tree.parent < 0)
    assert roots.tolist() == [int(np.argmax(x.sum(axis=0)))]
    assert tree.parent[roots[0]] == -1


def test_fit_draws_config_n_samples_training_rows() -> None:
    # n_samples sets the new-place term's size (and the query cost); it must be honoured.
    x, _ = planted()
    model = FabMap.fit(sp.csr_matrix(x), FabMapConfig(dtype="float64", n_samples=7))
    assert model.n_samples == 7
    rows = {tuple(r) for r in x.astype(bool)}
    assert all(tuple(r) in rows for r in model._samples.counts.toarray().astype(bool))
    assert FabMap.fit(sp.csr_matrix(x), FabMapConfig(n_samples=1000)).n_samples == x.shape[0]


def test_sampled_model_without_samples_falls_back_to_mean_field() -> None:
    # A model built from a tree alone (FabMap(tree, config)) has no samples: its posterior
    # must use the mean-field new place, not an empty mean (NaN for every place).
    x, _ = planted()
    tree = fabmap.fit_chow_liu(sp.csr_matrix(x), F64)
    places = [np.flatnonzero(r) for r in x[:5]]
    bare = FabMap(tree, F64)
    bare.add_places(places)
    mf = FabMap(tree, FabMapConfig(dtype="float64", new_place="mean_field"))
    mf.add_places(places)
    words = np.flatnonzero(x[0])
    assert bare.n_samples == 0
    assert np.all(np.isfinite(bare.posterior(words)))
    np.testing.assert_allclose(bare.posterior(words), mf.posterior(words), rtol=1e-12)
    assert bare.new_place_log_likelihood(words) == pytest.approx(brute_loglik(bare, words, tree.marginal), abs=1e-9)


def test_leaving_out_keeps_all_samples_when_every_sample_is_of_the_best_place() -> None:
    # A map of one tag: every sample is labelled like the best place. Leaving them all out
    # would leave an empty new-place mean (NaN); the rule falls back to all samples.
    x, _ = planted()
    model = FabMap.fit(sp.csr_matrix(x), FabMapConfig(dtype="float64", n_samples=10), train_labels=["a"] * x.shape[0])
    model.add_places([np.flatnonzero(r) for r in x[:4]])
    words = np.flatnonzero(x[1])
    post = model.posterior_leaving_out(words, ["a"] * 4)
    assert np.all(np.isfinite(post))
    np.testing.assert_array_equal(post, model.posterior(words))


def test_posterior_smoothing_by_hand() -> None:
    # openFABMAP's sFactor: sigma * p + (1 - sigma) / (n_places + 1), which still sums to 1.
    x, _ = planted()
    plain = FabMap.fit(sp.csr_matrix(x), F64)
    smooth = FabMap.fit(sp.csr_matrix(x), FabMapConfig(dtype="float64", posterior_smoothing=0.8))
    for m in (plain, smooth):
        m.add_places([np.flatnonzero(r) for r in x[:5]])
    words = np.flatnonzero(x[2])
    p = plain.posterior(words)
    np.testing.assert_allclose(smooth.posterior(words), 0.8 * p + 0.2 / 6, rtol=1e-12)


def test_localize_accepts_a_posterior_equal_to_the_threshold() -> None:
    # "A best known-place posterior below it is not found": reaching it exactly is found.
    images, _, w = separated()
    model = FabMap.fit(fabmap.observations(images, w), F64)
    model.add_places(images)
    first = model.localize(images[4])
    assert first.best is not None
    model.config = FabMapConfig(dtype="float64", threshold=first.probability)
    again = model.localize(images[4])
    assert again.probability == first.probability and again.place == first.best


@pytest.mark.parametrize("p_new", [0.0, 1.0])
def test_config_refuses_a_certain_new_place_prior(p_new: float) -> None:
    # 0 or 1 puts log(0) into the posterior: every query new, or none ever.
    with pytest.raises(ValueError):
        FabMapConfig(p_new_place=p_new)


def test_refresh_marginals_rebuilds_the_new_place_samples_too() -> None:
    # The new-place term must follow the refreshed tree, or a refreshed map compares its
    # places (new constants) with samples built on the old ones.
    images, _, w = separated()
    x = fabmap.observations(images, w)
    model = FabMap.fit(x[:12], F64)
    model.add_places(images[:4])
    _ = model.posterior(images[5])  # caches built on the old marginals
    model.refresh_marginals(x)
    ref = FabMap(model.tree, F64)
    ref.set_samples(model._samples.counts)
    ref.add_places(images[:4])
    np.testing.assert_allclose(model.sample_models, ref.sample_models, rtol=1e-12)
    assert model.new_place_log_likelihood(images[5]) == pytest.approx(ref.new_place_log_likelihood(images[5]), abs=1e-9)
    np.testing.assert_allclose(model.posterior(images[5]), ref.posterior(images[5]), rtol=1e-9)
