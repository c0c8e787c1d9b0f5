"""FAB-MAP 1.0 (Cummins and Newman, IJRR 2008): place recognition as a posterior over places.

An observation is the set of visual words present in an image: a binary vector Z over
the vocabulary. Words are not independent, so their joint distribution is modelled by
a Chow-Liu tree learned from training images. Each place L_i is a vector of
p(e_q = 1 | L_i), the probability that the scene element behind word q exists there;
a detector model p(z | e) links elements to observed words.

What is implemented, in the paper's terms (section "Approximating High-dimensional
Discrete Distributions" / "Observation likelihood"; openFABMAP's ``inference.cpp``
uses the same formulas, which we checked our reading against):

* Chow-Liu tree: maximum spanning tree of the pairwise mutual information between
  word presences, ``p(Z) ~ p(z_r) prod_q p(z_q | z_pq)``.
* Likelihood under the tree:
  ``p(Z_k | L_i) ~ p(z_r | L_i) prod_q p(z_q | z_pq, L_i)`` with
  ``p(z_q | z_pq, L_i) = sum_{s in {0,1}} p(z_q | e_q = s, z_pq) p(e_q = s | L_i)`` and
  ``p(z_q | e_q, z_p) = beta / (alpha + beta)``,
  ``alpha = p(z_q) p(not z_q | e_q) p(not z_q | z_p)``,
  ``beta = p(not z_q) p(z_q | e_q) p(z_q | z_p)``
  (``z_q`` is the observed value and ``not z_q`` its complement). For a root the
  same formula with ``p(z_q | z_p)`` replaced by the marginal reduces exactly to the
  paper's ``p(z_r | e_r)``, so roots are stored with their marginal as "conditional"
  and treated uniformly.
* Place model from one observation (the paper's place update with the detector model
  and the prior p(e_q)): ``p(e_q=1 | L, z_q) = p(z_q | e_q=1) p(e_q=1) / sum_s p(z_q | e_q=s) p(e_q=s)``;
  the prior p(e_q = 1) is the training marginal p(z_q = 1), as in openFABMAP.
  A place made of several images (a tag) uses either the mean of its members'
  single-image models (``group_mode="mean"``; equal to ``b + (a - b) * f`` with f the
  fraction of members showing the word) or the recursive Bayes update applied to
  every member in turn (``group_mode="bayes"``; sharper, and overconfident because
  views of one place are not independent).
* New place: ``p(Z | L_new)`` by the paper's Monte Carlo approximation, the mean
  likelihood over place models built from single sample observations, or the
  mean-field approximation (one place whose ``p(e_q | L) = p(e_q)``).
* Posterior: ``p(L_i | Z) ~ p(Z | L_i) p(L_i)`` with prior ``p_new_place`` on the new
  place and the rest uniform over known places, normalised by log-sum-exp.

Approximations beyond the paper's own:

* Candidate edges. The mutual information of every word pair is computed exactly
  (pairs that never co-occur included: their MI depends on the marginals only, and
  the count formula gives it with a co-occurrence count of 0), one block of words at
  a time from sparse co-occurrence counts ``X[:, B].T @ X``, so memory stays
  O(block * n_words). Only the ``candidate_k`` best partners of each word are kept as
  edges for the spanning tree; with ``candidate_k >= n_words - 1`` the tree is the
  exact Chow-Liu tree. If the kept graph is disconnected, Boruvka sweeps add each
  component's best outgoing edge (again exact MI over all pairs) until one tree
  remains. The result is exact whenever no tree edge of the true maximum spanning
  tree falls outside every word's top ``candidate_k``; ``python -m
  experiments.fabmap_train --check-exact`` measures the loss on synthetic data.
* ``posterior_smoothing`` (openFABMAP's ``sFactor``) is off by default.

Arrays in, arrays out: numpy and scipy only.
"""

from __future__ import annotations

import io
import json
import threading
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.special import logsumexp

__all__ = [
    "FabMapConfig",
    "ChowLiuTree",
    "FabMap",
    "FabMapMatch",
    "observations",
    "fit_chow_liu",
    "word_state_table",
]

FORMAT_VERSION = 1


@dataclass(frozen=True)
class FabMapConfig:
    """FAB-MAP settings.

    ``p_z_given_e`` / ``p_z_given_not_e``: detector model p(z=1|e=1), p(z=1|e=0)
    (the paper's 0.39 and 0.005). ``alpha``: Laplace/Dirichlet pseudo-count for the
    tree's marginals and conditionals. ``candidate_k``: best MI partners kept per word
    as spanning-tree candidates. ``block_elements``: size of one (block x n_words)
    co-occurrence block, bounding training memory. ``new_place``: "sampled" (Monte
    Carlo) or "mean_field". ``n_samples``: sample observations drawn from the training
    set when none are given. ``p_new_place``: prior of the new place. ``threshold``:
    a best known-place posterior below it is "not found". ``group_mode``: "mean" or
    "bayes" (see module docstring). ``posterior_smoothing``: sigma in
    ``sigma * p + (1 - sigma) / n`` (1.0 = off). ``dtype``: storage of the per-place
    arrays ("float32" or "float64").
    """

    p_z_given_e: float = 0.39
    p_z_given_not_e: float = 0.005
    alpha: float = 1.0
    candidate_k: int = 64
    block_elements: int = 2_000_000
    new_place: str = "sampled"
    n_samples: int = 250
    p_new_place: float = 0.1
    threshold: float = 0.9
    group_mode: str = "mean"
    posterior_smoothing: float = 1.0
    dtype: str = "float32"
    seed: int = 1234

    def __post_init__(self) -> None:
        if not 0.0 < self.p_z_given_not_e < self.p_z_given_e < 1.0:
            raise ValueError("need 0 < p_z_given_not_e < p_z_given_e < 1")
        if self.alpha <= 0:
            raise ValueError(f"alpha must be > 0, got {self.alpha}")
        if self.candidate_k < 1:
            raise ValueError(f"candidate_k must be >= 1, got {self.candidate_k}")
        if self.new_place not in ("sampled", "mean_field"):
            raise ValueError(f"new_place must be 'sampled' or 'mean_field', got {self.new_place!r}")
        if self.group_mode not in ("mean", "bayes"):
            raise ValueError(f"group_mode must be 'mean' or 'bayes', got {self.group_mode!r}")
        if not 0.0 < self.p_new_place < 1.0:
            raise ValueError(f"p_new_place must be in (0, 1), got {self.p_new_place}")
        if not 0.0 < self.posterior_smoothing <= 1.0:
            raise ValueError(f"posterior_smoothing must be in (0, 1], got {self.posterior_smoothing}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> FabMapConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in known})


def observations(word_lists: Sequence[np.ndarray], n_words: int) -> sp.csr_matrix:
    """Word-presence matrix: one (n_i,) int array of word ids per image (repeats and
    ids outside ``[0, n_words)`` allowed, the latter dropped) -> (n_images, n_words)
    bool CSR with sorted indices."""
    indptr = np.zeros(len(word_lists) + 1, np.int64)
    columns = []
    for row, words in enumerate(word_lists):
        w = np.asarray(words).ravel()
        w = np.unique(w[(w >= 0) & (w < n_words)]).astype(np.int32)
        columns.append(w)
        indptr[row + 1] = indptr[row] + w.size
    indices = np.concatenate(columns) if columns else np.zeros(0, np.int32)
    return sp.csr_matrix((np.ones(indices.size, bool), indices, indptr), shape=(len(word_lists), n_words))


def _as_presence(x: sp.spmatrix | np.ndarray) -> sp.csr_matrix:
    """Any (n, W) matrix -> bool CSR, nonzero meaning present."""
    m = sp.csr_matrix(x)
    m = m.astype(bool)
    m.eliminate_zeros()
    m.sort_indices()
    return m


@dataclass
class ChowLiuTree:
    """A Chow-Liu tree (a forest if ``n_components > 1``) over binary word presences.

    ``parent``: (W,) int32, -1 for roots. ``marginal``: (W,) float64 p(z_q = 1).
    ``cond``: (W, 2, 2) float64, ``cond[q, a, b] = p(z_q = b | z_parent(q) = a)``; for
    a root both rows equal (1 - marginal, marginal). ``total_mi``: sum of the
    empirical mutual information (nats) of the tree's edges. ``n_train``: images it
    was learned from.
    """

    parent: np.ndarray
    marginal: np.ndarray
    cond: np.ndarray
    total_mi: float = 0.0
    n_train: int = 0

    @property
    def n_words(self) -> int:
        return int(self.parent.shape[0])

    @property
    def n_components(self) -> int:
        return int(np.count_nonzero(self.parent < 0))


def _xlogx_table(n: int) -> np.ndarray:
    """(n + 1,) float64 with ``t[c] = c log c`` (``t[0] = 0``): MI from integer counts
    becomes table look-ups, no logarithm per pair."""
    c = np.arange(n + 1, dtype=np.float64)
    t = np.zeros(n + 1, np.float64)
    t[1:] = c[1:] * np.log(c[1:])
    return t


class _MutualInformation:
    """Exact empirical MI between word presences, one block of words at a time.

    ``n * MI(u, v) = sum_ab t(n_ab) - t(n_u) - t(n - n_u) - t(n_v) - t(n - n_v) + t(n)``
    with ``t(c) = c log c`` and the 2x2 counts from the co-occurrence count ``n_uv``.
    The formula holds for ``n_uv = 0`` too, so pairs that never co-occur get their
    exact MI (which depends on the marginals only) at no extra cost.
    """

    def __init__(self, x: sp.csr_matrix, block_elements: int) -> None:
        self.n, self.w = x.shape
        self.xi = x.astype(np.int32).tocsr()
        self.xt = self.xi.T.tocsr()
        self.counts = np.bincount(x.indices, minlength=self.w).astype(np.int64)
        self.t = _xlogx_table(self.n)
        self.marginal_term = self.t[self.counts] + self.t[self.n - self.counts]
        self.block = max(1, int(block_elements) // max(1, self.w))

    def blocks(self) -> Iterator[np.ndarray]:
        """(k,) int64 word ids, ``self.block`` at a time, covering all W words in order."""
        for start in range(0, self.w, self.block):
            yield np.arange(start, min(self.w, start + self.block))

    def rows(self, words: np.ndarray) -> np.ndarray:
        """(len(words), W) float64 MI of each listed word with every word; the
        self-pair is -inf so it is never a candidate."""
        co = (self.xt[words] @ self.xi).toarray().astype(np.int64)
        nu = self.counts[words][:, None]
        nv = self.counts[None, :]
        t = self.t
        mi = t[co] + t[nu - co] + t[nv - co] + t[self.n - nu - nv + co]
        mi -= self.marginal_term[words][:, None]
        mi -= self.marginal_term[None, :]
        mi += t[self.n]
        mi /= self.n
        # Rounding leaves tiny negatives where MI is 0; MI is never negative.
        np.maximum(mi, 0.0, out=mi)
        mi[np.arange(words.size), words] = -np.inf
        return mi

    def pair(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(E,) float64 MI of the pairs (u[e], v[e])."""
        if u.size == 0:
            return np.zeros(0, np.float64)
        xc = self.xi.tocsc()
        co = np.asarray(xc[:, u].multiply(xc[:, v]).sum(axis=0)).ravel().astype(np.int64)
        nu, nv, t = self.counts[u], self.counts[v], self.t
        mi = t[co] + t[nu - co] + t[nv - co] + t[self.n - nu - nv + co]
        mi = (mi - self.marginal_term[u] - self.marginal_term[v] + t[self.n]) / self.n
        return np.maximum(mi, 0.0)


def _spanning_forest(w: int, u: np.ndarray, v: np.ndarray, mi: np.ndarray) -> sp.csr_matrix:
    """Maximum spanning forest of the candidate edges (u < v, unique): a (W, W)
    upper-or-lower triangular sparse matrix whose nonzeros are the forest's edges.

    ``minimum_spanning_tree`` ignores explicit zeros, so weights are shifted to be
    strictly positive: ``(max + 1) - mi``. A constant shift keeps the optimum because
    every spanning forest of the same graph has the same number of edges.
    """
    if u.size == 0:
        return sp.csr_matrix((w, w))
    weight = (float(mi.max()) + 1.0) - mi
    graph = sp.csr_matrix((weight, (u, v)), shape=(w, w))
    return csgraph.minimum_spanning_tree(graph)


def _unique_edges(u: np.ndarray, v: np.ndarray, mi: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges as (min, max) pairs without duplicates; a duplicate keeps its first MI
    (csr construction would otherwise add the two weights)."""
    a, b = np.minimum(u, v), np.maximum(u, v)
    keys = a.astype(np.int64) * w + b
    _, first = np.unique(keys, return_index=True)
    return a[first], b[first], mi[first]


def fit_chow_liu(x: sp.spmatrix | np.ndarray, config: FabMapConfig = FabMapConfig()) -> ChowLiuTree:
    """Learn a Chow-Liu tree from (n_images, n_words) presences (any sparse/dense
    matrix, nonzero = present).

    Zero images give a forest of roots with marginal 0.5 (pure smoothing); zero words
    give empty arrays.
    """
    x = _as_presence(x)
    n, w = x.shape
    alpha = float(config.alpha)
    counts = np.bincount(x.indices, minlength=w).astype(np.int64) if w else np.zeros(0, np.int64)
    parent = np.full(w, -1, np.int32)
    if n == 0 or w < 2:
        return _tree_from_parents(x, parent, counts, alpha, total_mi=0.0)

    mi_calc = _MutualInformation(x, config.block_elements)
    k = min(int(config.candidate_k), w - 1)
    eu, ev, emi = [], [], []
    for words in mi_calc.blocks():
        mi = mi_calc.rows(words)
        if k < w - 1:
            top = np.argpartition(-mi, k - 1, axis=1)[:, :k]
        else:
            top = np.argsort(-mi, axis=1)[:, :k]
        eu.append(np.repeat(words, k))
        ev.append(top.ravel())
        emi.append(np.take_along_axis(mi, top, axis=1).ravel())
    u, v, mi_e = _unique_edges(np.concatenate(eu), np.concatenate(ev), np.concatenate(emi), w)

    forest = _spanning_forest(w, u, v, mi_e)
    n_comp, labels = csgraph.connected_components(forest, directed=False)
    # Boruvka: each sweep adds every component's best edge to another component, at
    # least halving the number of components.
    while n_comp > 1:
        best_u, best_v, best_mi = [], [], []
        for words in mi_calc.blocks():
            mi = mi_calc.rows(words)
            mi[labels[words][:, None] == labels[None, :]] = -np.inf
            j = np.argmax(mi, axis=1)
            best_u.append(words)
            best_v.append(j)
            best_mi.append(mi[np.arange(words.size), j])
        bu, bv, bm = np.concatenate(best_u), np.concatenate(best_v), np.concatenate(best_mi)
        # Keep, per component, its single best outgoing edge.
        order = np.lexsort((-bm, labels[bu]))
        first = order[np.concatenate(([True], np.diff(labels[bu][order]) != 0))]
        u, v, mi_e = _unique_edges(
            np.concatenate([u, bu[first]]), np.concatenate([v, bv[first]]), np.concatenate([mi_e, bm[first]]), w
        )
        forest = _spanning_forest(w, u, v, mi_e)
        n_comp, labels = csgraph.connected_components(forest, directed=False)

    coo = forest.tocoo()
    tree_u, tree_v = coo.row.astype(np.int64), coo.col.astype(np.int64)
    total_mi = float(mi_calc.pair(tree_u, tree_v).sum())
    parent = _orient(w, tree_u, tree_v, counts)
    return _tree_from_parents(x, parent, counts, alpha, total_mi)


def _orient(w: int, u: np.ndarray, v: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Parents of an undirected forest, rooted at each component's most frequent
    word (any root gives the same tree distribution; a frequent one is a stable,
    deterministic choice)."""
    parent = np.full(w, -1, np.int32)
    graph = sp.csr_matrix((np.ones(u.size), (u, v)), shape=(w, w))
    graph = graph + graph.T
    n_comp, labels = csgraph.connected_components(graph, directed=False)
    order = np.lexsort((np.arange(w), -counts, labels))
    roots = order[np.concatenate(([True], np.diff(labels[order]) != 0))]
    for root in roots:
        nodes, pred = csgraph.breadth_first_order(graph, int(root), directed=False, return_predecessors=True)
        parent[nodes] = pred[nodes]
        parent[root] = -1
    return parent


def _tree_from_parents(
    x: sp.csr_matrix, parent: np.ndarray, counts: np.ndarray, alpha: float, total_mi: float
) -> ChowLiuTree:
    """Smoothed marginals and conditionals for a given tree structure."""
    n, w = x.shape
    marginal = (counts + alpha) / (n + 2.0 * alpha)
    cond = np.empty((w, 2, 2), np.float64)
    cond[:, :, 1] = marginal[:, None]
    child = np.flatnonzero(parent >= 0)
    if child.size:
        par = parent[child].astype(np.int64)
        xc = x.astype(np.int32).tocsc()
        co = np.asarray(xc[:, child].multiply(xc[:, par]).sum(axis=0)).ravel().astype(np.float64)
        n_par, n_child = counts[par].astype(np.float64), counts[child].astype(np.float64)
        cond[child, 1, 1] = (co + alpha) / (n_par + 2.0 * alpha)
        cond[child, 0, 1] = (n_child - co + alpha) / (n - n_par + 2.0 * alpha)
    cond[:, :, 0] = 1.0 - cond[:, :, 1]
    return ChowLiuTree(parent.astype(np.int32), marginal, cond, float(total_mi), int(n))


def word_state_table(tree: ChowLiuTree, p_z_given_e: float, p_z_given_not_e: float) -> np.ndarray:
    """(W, 2, 2, 2) float64 ``T[q, e, zp, z] = p(z_q = z | e_q = e, z_parent = zp)``
    by the paper's alpha/beta formula (module docstring). Roots use their marginal in
    place of the parent conditional, which reduces to p(z_q | e_q)."""
    w = tree.n_words
    detector = np.array([[1 - p_z_given_not_e, p_z_given_not_e], [1 - p_z_given_e, p_z_given_e]])  # [e, z]
    pz = np.stack([1 - tree.marginal, tree.marginal], axis=1)  # [q, z]
    table = np.empty((w, 2, 2, 2), np.float64)
    for e in (0, 1):
        for zp in (0, 1):
            for z in (0, 1):
                a = pz[:, z] * detector[e, 1 - z] * tree.cond[:, zp, 1 - z]
                b = pz[:, 1 - z] * detector[e, z] * tree.cond[:, zp, z]
                table[:, e, zp, z] = b / (a + b)
    return table


@dataclass
class FabMapMatch:
    """One query's answer. ``place``: position of the best known place, or None when
    its posterior is under the threshold. ``probability``: that best posterior.
    ``new_place``: posterior of the new place. ``posterior``: (n_places + 1,)
    float64, the last entry the new place."""

    place: int | None
    best: int | None
    probability: float
    new_place: float
    posterior: np.ndarray


class _PlaceSet:
    """Place models stored as sparse member counts plus dense per-query caches.

    ``counts``: (P, W) float64 CSR, how many of the place's member images show each
    word. ``members``: (P,) int64. Caches, word-major so a query gathers contiguous
    rows: ``m`` (W, P) p(e_q = 1 | L), ``log00`` (W, P) log p(z_q=0 | z_p=0, L),
    ``base`` (P,) float64 their column sums (the log-likelihood of the all-absent
    observation).

    The caches are computed on first use after ``append(..., lazy=True)`` or
    ``rebuild``: for a per-image model of ie-tower-dev they are about 190 MB and
    0.8 s, which a loaded index should pay only when it is asked with FAB-MAP.
    """

    def __init__(self, n_words: int, dtype: np.dtype) -> None:
        self.n_words = n_words
        self.dtype = dtype
        self.counts = sp.csr_matrix((0, n_words), dtype=np.float64)
        self.members = np.zeros(0, np.int64)
        self._cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = (
            np.zeros((n_words, 0), dtype),
            np.zeros((n_words, 0), dtype),
            np.zeros(0, np.float64),
        )
        self._owner: FabMap | None = None
        # Concurrent queries on a just-loaded model must compute the caches once.
        self._lock = threading.Lock()

    @property
    def size(self) -> int:
        return int(self.members.shape[0])

    def _caches(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cache = self._cache
        if cache is not None:
            return cache
        with self._lock:
            if self._cache is None:
                assert self._owner is not None  # only append and rebuild drop the caches, and they set it
                m = self._models(self._owner, self.counts, self.members)
                log00 = self._log00(self._owner, m)
                self._cache = (m, log00, log00.sum(axis=0, dtype=np.float64))
            return self._cache

    @property
    def m(self) -> np.ndarray:
        return self._caches()[0]

    @property
    def log00(self) -> np.ndarray:
        return self._caches()[1]

    @property
    def base(self) -> np.ndarray:
        return self._caches()[2]

    def set_caches(self, m: np.ndarray, log00: np.ndarray) -> None:
        """Write the caches directly (the mean-field place, which has no member counts)."""
        self._cache = (m, log00, log00.sum(axis=0, dtype=np.float64))

    def _models(self, model: FabMap, counts: sp.csr_matrix, members: np.ndarray) -> np.ndarray:
        """(W, p) p(e_q = 1 | L) for the given places."""
        p = members.shape[0]
        out = np.empty((self.n_words, p), self.dtype)
        chunk = max(1, 4_000_000 // max(1, self.n_words))
        for start in range(0, p, chunk):
            c = counts[start : start + chunk].toarray().T  # (W, c)
            n = members[start : start + chunk][None, :].astype(np.float64)
            if model.config.group_mode == "mean":
                m = model._e_absent[:, None] + (model._e_present - model._e_absent)[:, None] * (c / n)
            else:
                logit = model._prior_logit[:, None] + c * model._llr_present + (n - c) * model._llr_absent
                # Clipped: thousands of images of one place push the logit past exp's range;
                # the probability is 0 or 1 to float precision long before.
                m = 1.0 / (1.0 + np.exp(-np.clip(logit, -500.0, 500.0)))
            out[:, start : start + chunk] = m
        return out

    def _log00(self, model: FabMap, m: np.ndarray) -> np.ndarray:
        p0 = model._table[:, 0, 0, 0].astype(self.dtype)[:, None]
        d = (model._table[:, 1, 0, 0] - model._table[:, 0, 0, 0]).astype(self.dtype)[:, None]
        return np.log(p0 + m * d)

    def append(self, model: FabMap, counts: sp.csr_matrix, members: np.ndarray, lazy: bool = False) -> None:
        """Add places; their caches are computed now, or with ``lazy`` (or while the
        caches are still pending) on first use."""
        self.counts = sp.vstack([self.counts, counts.astype(np.float64)]).tocsr()
        self.members = np.concatenate([self.members, members.astype(np.int64)])
        self._owner = model
        if lazy or self._cache is None:
            self._cache = None
            return
        m = self._models(model, counts, members)
        log00 = self._log00(model, m)
        old_m, old_log00, old_base = self._cache
        self._cache = (
            np.concatenate([old_m, m], axis=1),
            np.concatenate([old_log00, log00], axis=1),
            np.concatenate([old_base, log00.sum(axis=0, dtype=np.float64)]),
        )

    def remove(self, positions: np.ndarray) -> None:
        keep = np.ones(self.size, bool)
        keep[positions] = False
        self.counts = self.counts[np.flatnonzero(keep)]
        self.members = self.members[keep]
        if self._cache is not None:
            m, log00, base = self._cache
            self._cache = (np.ascontiguousarray(m[:, keep]), np.ascontiguousarray(log00[:, keep]), base[keep])

    def rebuild(self, model: FabMap) -> None:
        """Recompute the caches from the member counts (on first use) with ``model``'s
        current constants."""
        self._owner = model
        self._cache = None

    def loglik(self, active: np.ndarray, p0: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(P,) float64 log p(Z | L) given the query's active words (those whose
        (z_q, z_parent) is not (0, 0)) and their p(z_q | e=0, z_p), p(.|e=1) - p(.|e=0)."""
        if self.size == 0:
            return np.zeros(0, np.float64)
        if active.size == 0:
            return self.base.copy()
        lik = p0[:, None] + self.m[active] * d[:, None]
        correction = np.log(lik).sum(axis=0, dtype=np.float64) - self.log00[active].sum(axis=0, dtype=np.float64)
        return self.base + correction


class FabMap:
    """A Chow-Liu tree, the known places and the new-place samples.

    Build with ``FabMap.fit`` (learns the tree) or ``FabMap(tree, config)`` (a tree
    you have), then ``add_places``. Queries are (n,) int arrays of word ids.
    """

    def __init__(self, tree: ChowLiuTree, config: FabMapConfig = FabMapConfig()) -> None:
        self.config = config
        self.tree = tree
        self._dtype = np.dtype(config.dtype)
        self._places = _PlaceSet(tree.n_words, self._dtype)
        self._samples = _PlaceSet(tree.n_words, self._dtype)
        self._mean_field = _PlaceSet(tree.n_words, self._dtype)
        self.sample_labels: list[str] | None = None
        self._prepare()

    # -- derived per-word constants -------------------------------------------------

    def _prepare(self) -> None:
        """Per-word constants from the tree and detector model; the place caches
        depend on them and are rebuilt by the callers that change them."""
        c = self.config
        tree = self.tree
        self._table = word_state_table(tree, c.p_z_given_e, c.p_z_given_not_e)
        prior = tree.marginal  # p(e_q = 1), the training marginal as in openFABMAP
        self._prior = prior
        p1, p0 = c.p_z_given_e, c.p_z_given_not_e
        self._e_present = p1 * prior / (p1 * prior + p0 * (1 - prior))
        self._e_absent = (1 - p1) * prior / ((1 - p1) * prior + (1 - p0) * (1 - prior))
        self._prior_logit = np.log(prior) - np.log1p(-prior)
        self._llr_present = float(np.log(p1 / p0))
        self._llr_absent = float(np.log((1 - p1) / (1 - p0)))
        self._parent = tree.parent.astype(np.int64)
        self._has_parent = self._parent >= 0
        self._parent_or_self = np.where(self._has_parent, self._parent, 0)
        # The mean-field place: p(e_q | L) = p(e_q); one "member" whose Bayes update
        # would be wrong, so its model is written directly.
        mf = self._mean_field = _PlaceSet(tree.n_words, self._dtype)
        m = prior.astype(self._dtype)[:, None]
        mf.counts = sp.csr_matrix((1, tree.n_words), dtype=np.float64)
        mf.members = np.ones(1, np.int64)
        mf.set_caches(m, mf._log00(self, m))

    # -- construction ---------------------------------------------------------------

    @classmethod
    def fit(
        cls,
        train: sp.spmatrix | np.ndarray,
        config: FabMapConfig = FabMapConfig(),
        samples: sp.spmatrix | np.ndarray | None = None,
        train_labels: Sequence[str] | None = None,
    ) -> FabMap:
        """Learn the tree from (n_train, W) presences; new-place samples are
        ``samples`` (n_s, W) if given, else ``config.n_samples`` training rows drawn
        with ``config.seed``.

        Samples should come from places that are not in the map (other buildings,
        held-out walks): a query that resembles one of them as much as its own place
        loses about ``p_new / (1 - p_new) * n_places / n_samples`` of its posterior to
        the new place.
        """
        train = _as_presence(train)
        model = cls(fit_chow_liu(train, config), config)
        if samples is None:
            rng = np.random.default_rng(config.seed)
            n = train.shape[0]
            rows = np.sort(rng.choice(n, min(n, config.n_samples), replace=False)) if n else np.zeros(0, np.int64)
            samples = train[rows]
            labels = [str(train_labels[int(r)]) for r in rows] if train_labels is not None else None
            model.set_samples(samples, labels)
        else:
            model.set_samples(samples)
        return model

    def set_samples(self, samples: sp.spmatrix | np.ndarray, labels: Sequence[str] | None = None) -> None:
        """Replace the new-place samples: (n_s, W) presences, one place each, with an
        optional label each (the place a sample was drawn from; see ``posterior_leaving_out``)."""
        s = _as_presence(samples)
        self._check_width(s)
        if labels is not None and len(labels) != s.shape[0]:
            raise ValueError(f"{len(labels)} labels for {s.shape[0]} samples")
        self.sample_labels = None if labels is None else [str(label) for label in labels]
        self._samples = _PlaceSet(self.n_words, self._dtype)
        self._samples.append(self, s.astype(np.float64), np.ones(s.shape[0], np.int64))

    def add_places(self, word_lists: Sequence[np.ndarray], groups: Sequence | None = None) -> np.ndarray:
        """Add places from images given as (n_i,) int word-id arrays.

        Without ``groups`` every image is a place. With ``groups`` (one hashable label
        per image, e.g. a tag) each distinct label becomes one place, in order of first
        appearance. Returns (n_new,) int64 positions of the new places.
        """
        x = observations(word_lists, self.n_words)
        return self.add_place_observations(x, groups)

    def add_place_observations(self, x: sp.spmatrix | np.ndarray, groups: Sequence | None = None) -> np.ndarray:
        """``add_places`` from an (n_images, W) presence matrix."""
        x = _as_presence(x)
        self._check_width(x)
        start = self._places.size
        if x.shape[0] == 0:
            return np.zeros(0, np.int64)
        if groups is None:
            counts, members = x.astype(np.float64), np.ones(x.shape[0], np.int64)
        else:
            if len(groups) != x.shape[0]:
                raise ValueError(f"{len(groups)} group labels for {x.shape[0]} images")
            index: dict = {}
            code = np.array([index.setdefault(g, len(index)) for g in groups], np.int64)
            assign = sp.csr_matrix((np.ones(code.size), (code, np.arange(code.size))), shape=(len(index), code.size))
            counts = (assign @ x.astype(np.float64)).tocsr()
            members = np.bincount(code, minlength=len(index)).astype(np.int64)
        self._places.append(self, counts, members)
        return np.arange(start, self._places.size, dtype=np.int64)

    def remove_places(self, positions: Sequence[int] | np.ndarray) -> None:
        """Drop places by position; later places move down (np.delete order)."""
        pos = np.asarray(positions, np.int64).ravel()
        if pos.size == 0:
            return
        if pos.min() < -self.n_places or pos.max() >= self.n_places:
            raise IndexError(f"place positions out of range 0..{self.n_places - 1}")
        self._places.remove(pos)

    def refresh_marginals(self, train: sp.spmatrix | np.ndarray) -> None:
        """Re-estimate the tree's marginals and conditionals (same structure) from
        new training presences, and rebuild every place model from its stored member
        counts."""
        x = _as_presence(train)
        self._check_width(x)
        counts = np.bincount(x.indices, minlength=self.n_words).astype(np.int64)
        self.tree = _tree_from_parents(x, self.tree.parent, counts, float(self.config.alpha), self.tree.total_mi)
        self._prepare()
        self._places.rebuild(self)
        self._samples.rebuild(self)

    # -- properties -----------------------------------------------------------------

    @property
    def n_words(self) -> int:
        return self.tree.n_words

    @property
    def n_places(self) -> int:
        return self._places.size

    @property
    def n_samples(self) -> int:
        return self._samples.size

    @property
    def place_models(self) -> np.ndarray:
        """(n_places, W) p(e_q = 1 | L_i) in ``config.dtype`` (a transposed view)."""
        return self._places.m.T

    @property
    def sample_models(self) -> np.ndarray:
        """(n_samples, W) p(e_q = 1 | L_u) of the new-place samples."""
        return self._samples.m.T

    @property
    def place_members(self) -> np.ndarray:
        """(n_places,) int64 images behind each place."""
        return self._places.members.copy()

    def _check_width(self, x: sp.spmatrix) -> None:
        if x.shape[1] != self.n_words:
            raise ValueError(f"observations have {x.shape[1]} words, the model {self.n_words}")

    # -- queries --------------------------------------------------------------------

    def _active(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Words whose state (z_q, z_parent) is not (0, 0), with p(z_q | e=0, z_p)
        and p(z_q | e=1, z_p) - p(z_q | e=0, z_p) for each, in ``config.dtype``."""
        w = np.asarray(words).ravel()
        w = w[(w >= 0) & (w < self.n_words)].astype(np.int64)
        z = np.zeros(self.n_words, bool)
        z[w] = True
        zp = z[self._parent_or_self] & self._has_parent
        active = np.flatnonzero(z | zp)
        za, zpa = z[active].astype(np.int64), zp[active].astype(np.int64)
        p0 = self._table[active, 0, zpa, za]
        p1 = self._table[active, 1, zpa, za]
        return active, p0.astype(self._dtype), (p1 - p0).astype(self._dtype)

    def log_likelihoods(self, words: np.ndarray) -> np.ndarray:
        """(n_places,) float64 log p(Z | L_i) for one query of (n,) int word ids."""
        return self._places.loglik(*self._active(words))

    def new_place_log_likelihood(self, words: np.ndarray) -> float:
        """log p(Z | L_new): log of the mean sample likelihood ("sampled"; with no
        samples it falls back to mean field) or the mean-field place's."""
        state = self._active(words)
        if self.config.new_place == "sampled" and self._samples.size:
            ll = self._samples.loglik(*state)
            return float(logsumexp(ll) - np.log(ll.size))
        return float(self._mean_field.loglik(*state)[0])

    def posterior(self, words: np.ndarray) -> np.ndarray:
        """(n_places + 1,) float64 p(L_i | Z), the last entry the new place."""
        state = self._active(words)
        known = self._places.loglik(*state)
        if self.config.new_place == "sampled" and self._samples.size:
            ll = self._samples.loglik(*state)
            new = float(logsumexp(ll) - np.log(ll.size))
        else:
            new = float(self._mean_field.loglik(*state)[0])
        return self._normalise(known, new)

    def posterior_leaving_out(self, words: np.ndarray, place_labels: Sequence[str]) -> np.ndarray:
        """``posterior`` with the samples labelled like the likeliest known place left out
        of the new-place term. ``place_labels``: (n_places,) the label of each place.

        For samples drawn from the map itself (``sample_labels``): a view of a mapped
        place must not look new because it resembles its own place's images, which
        the paper's samples (from other places) never include.
        """
        state = self._active(words)
        known = self._places.loglik(*state)
        if self.config.new_place != "sampled" or not self._samples.size or self.sample_labels is None or not known.size:
            return self.posterior(words)
        ll = self._samples.loglik(*state)
        best = place_labels[int(np.argmax(known))]
        keep = np.array([label != best for label in self.sample_labels], bool)
        ll = ll[keep] if keep.any() else ll
        return self._normalise(known, float(logsumexp(ll) - np.log(ll.size)))

    def _normalise(self, known: np.ndarray, new: float) -> np.ndarray:
        p_new = float(self.config.p_new_place)
        n = known.size
        if n == 0:
            return np.ones(1, np.float64)
        log_joint = np.empty(n + 1, np.float64)
        log_joint[:n] = known + np.log((1.0 - p_new) / n)
        log_joint[n] = new + np.log(p_new)
        post = np.exp(log_joint - logsumexp(log_joint))
        sigma = float(self.config.posterior_smoothing)
        if sigma < 1.0:
            post = sigma * post + (1.0 - sigma) / post.size
        return post / post.sum()

    def posteriors(self, word_lists: Sequence[np.ndarray]) -> np.ndarray:
        """(n_queries, n_places + 1) float64, one ``posterior`` per row."""
        out = np.zeros((len(word_lists), self.n_places + 1), np.float64)
        for i, words in enumerate(word_lists):
            out[i] = self.posterior(words)
        return out

    def localize(self, words: np.ndarray) -> FabMapMatch:
        """The best known place if its posterior reaches ``config.threshold``."""
        post = self.posterior(words)
        if self.n_places == 0:
            return FabMapMatch(None, None, 0.0, float(post[-1]), post)
        best = int(np.argmax(post[:-1]))
        prob = float(post[best])
        place = best if prob >= self.config.threshold else None
        return FabMapMatch(place, best, prob, float(post[-1]), post)

    # -- serialization --------------------------------------------------------------

    def to_bytes(self) -> bytes:
        """Tree, place and sample member counts, and the config, as one npz blob.

        The dense caches are not stored (they are recomputed exactly on load), so the
        blob grows with the places' word occurrences, not with places x words.
        """
        buffer = io.BytesIO()
        arrays: dict[str, Any] = {
            "parent": self.tree.parent.astype(np.int32),
            "marginal": self.tree.marginal,
            "cond": self.tree.cond,
            "tree_meta": np.array([self.tree.total_mi, self.tree.n_train], np.float64),
            "meta": np.frombuffer(
                json.dumps(
                    {
                        "format_version": FORMAT_VERSION,
                        "config": self.config.to_dict(),
                        "sample_labels": self.sample_labels,
                    }
                ).encode(),
                np.uint8,
            ),
        }
        for name, ps in (("places", self._places), ("samples", self._samples)):
            c = ps.counts.tocsr()
            arrays[f"{name}_indptr"] = c.indptr.astype(np.int64)
            arrays[f"{name}_indices"] = c.indices.astype(np.int32)
            arrays[f"{name}_data"] = c.data.astype(np.float64)
            arrays[f"{name}_members"] = ps.members.astype(np.int64)
        np.savez(buffer, **arrays)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, blob: bytes) -> FabMap:
        """Inverse of ``to_bytes``; raises ``ValueError`` on a damaged blob."""
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                meta = json.loads(z["meta"].tobytes().decode())
                tree_meta = z["tree_meta"]
                tree = ChowLiuTree(
                    z["parent"].astype(np.int32),
                    z["marginal"].astype(np.float64),
                    z["cond"].astype(np.float64),
                    float(tree_meta[0]),
                    int(tree_meta[1]),
                )
                parts = {}
                for name in ("places", "samples"):
                    members = z[f"{name}_members"].astype(np.int64)
                    counts = sp.csr_matrix(
                        (z[f"{name}_data"], z[f"{name}_indices"], z[f"{name}_indptr"]),
                        shape=(members.size, tree.n_words),
                    )
                    parts[name] = (counts, members)
            config = FabMapConfig.from_dict(meta["config"])
        except Exception as exc:  # any damage to the blob is one failure to the caller
            raise ValueError(f"fabmap blob is unreadable: {exc!r}") from exc
        model = cls(tree, config)
        # Lazy: the dense caches are built on the first query, not at load.
        model._places.append(model, *parts["places"], lazy=True)
        model._samples.append(model, *parts["samples"], lazy=True)
        labels = meta.get("sample_labels")
        model.sample_labels = None if labels is None else [str(label) for label in labels]
        return model
