"""Localization of one photo or a short sequence against a ``MapIndex``.

Stages, each switchable for ablations (``TESTS``):

1. rank: tf-idf cosine over the inverted file (always on);
2. ``homography``: ratio-test matching and a RANSAC homography for the top
   ``verify_top_n``; images under ``min_inliers`` are rejected, and the others are
   ordered by inliers (by similarity on a map of tiny frames: ``verified_order``).
   The top ``early_exit_top`` go first: when one reaches ``early_exit_inliers``, the
   others are not verified and query expansion is skipped;
3. ``query_expansion``: ``average`` (Chum et al. 2007: re-query with the mean of the
   query and its best verified results) or ``recursive`` (the thesis: re-query with
   each of the top results and keep what recurs);
4. ``graph``: the physical-graph test, a vote over place tags weighted by inliers
   and similarity (adjacent places may support each other: ``neighbour_support``);
   minority tags are rejected. With ``graph_winner="best_image"`` (the default) the
   answer is then the best verified image among the kept tags; with ``"votes"`` (the
   thesis) it is the vote winner;
5. ``sequence``: the views of a short walk are combined with a Viterbi pass over the
   building graph, so consecutive views sit at the same or adjacent places.

Without ``graph`` the place is the best verified image's tag (or, without
``homography`` either, the majority tag among the top ranked images: the thesis's
baseline). Arrays in, dataclasses out: no database, no HTTP.

``scorer="fabmap"`` replaces stage 1 with the FAB-MAP posterior over places (tags)
plus a new place (``MapIndex.fabmap``): candidates are the images of the likeliest
places, the homography test can follow, and the answer carries the posterior as its
probability (``fabmap_decide``). Query expansion and the graph test belong to the
tf-idf ranking and are skipped.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from app.vision import bow, confidence, features
from app.vision.map_index import MapIndex
from app.vision.verify import VerifyConfig, unpack_codes, verify_candidates

__all__ = [
    "TESTS",
    "LocalizerConfig",
    "PRESETS",
    "QueryFeatures",
    "Match",
    "ViewResult",
    "SequenceResult",
    "encode",
    "localize_view",
    "combine_sequence",
    "decide",
    "fabmap_decide",
    "graph_answer",
    "orders_by_similarity",
    "status_for",
    "localized_floor",
    "look_alike_inliers",
    "LEGACY_LOCALIZED_MIN_INLIERS",
    "self_calibrate",
    "fit_with_reliability",
    "CalibrationSampling",
    "FABMAP_TESTS",
    "UNRECORDED_CALIBRATION_SAMPLING",
]

TESTS = ("homography", "query_expansion", "graph", "sequence")
#: The tests that run with the FAB-MAP scorer, which ranks places itself.
FABMAP_TESTS = ("homography", "sequence")
SCORERS = ("tfidf", "fabmap")
EXPANSIONS = ("average", "recursive")
GRAPH_WINNERS = ("votes", "best_image")
VERIFIED_ORDERS = ("auto", "inliers", "similarity")
Adjacency = Callable[[str, str], bool]


@dataclass(frozen=True)
class LocalizerConfig:
    top_k: int = 30
    verify_top_n: int = 30
    min_inliers: int = 12
    expansion: str = "average"
    expansion_top: int = 5
    expansion_extra: int = 10
    vote_top: int = 5
    # The graph test's defaults were measured by bench/graph_variants.py on ie-tower-dev: the
    # vote winner with inliers squared and adjacent places adding a quarter of their votes (the
    # previous defaults) answered 88.3 % place top-1 on the stride split, these 89.8 %.
    inlier_power: float = 3.0
    neighbour_support: float = 0.0
    graph_min_share: float = 0.1
    graph_winner: str = "best_image"
    # How the images that pass the homography test are ordered: by inliers, or by their
    # tf-idf similarity (the test then only rejects). "auto": by similarity when most of
    # the map's images were described on the dense grid (``MapIndex.on_grid``), whose
    # inliers count repeated texture more than viewpoint (Corridor R@1 with the homography
    # test: 60.4 % by inliers against 90.1 % by similarity), else by inliers (ie-tower-dev's
    # stride split: 89.5 % place top-1 against 75.9 % from ranking).
    verified_order: str = "auto"
    # Early exit from the homography test: verify the top ``early_exit_top`` first, and when
    # one of them has ``early_exit_inliers`` or more, stop there and skip query expansion
    # (0 turns it off). On ie-tower-dev's stride split the best of the top 5 had 40 or more
    # inliers for 65 % of the questions, and each of those got the answer that verifying
    # all 30 and expanding gave (README, "Early exit from verification"). Not on a map whose
    # verified images are ordered by similarity: there inliers do not choose the answer.
    early_exit_top: int = 5
    early_exit_inliers: int = 40
    verify: VerifyConfig = field(default_factory=VerifyConfig)

    def __post_init__(self) -> None:
        if self.expansion not in EXPANSIONS:
            # Unchecked, any other word ran the average expansion under the typo's name.
            raise ValueError(f"expansion must be one of {EXPANSIONS}, not {self.expansion!r}")
        if self.graph_winner not in GRAPH_WINNERS:
            raise ValueError(f"graph_winner must be one of {GRAPH_WINNERS}, not {self.graph_winner!r}")
        if self.verified_order not in VERIFIED_ORDERS:
            raise ValueError(f"verified_order must be one of {VERIFIED_ORDERS}, not {self.verified_order!r}")
        if self.early_exit_top < 1 or self.early_exit_inliers < 0:
            raise ValueError(
                f"early_exit_top must be at least 1 and early_exit_inliers at least 0, not "
                f"{self.early_exit_top!r} and {self.early_exit_inliers!r}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, LocalizerConfig] = {
    "default": LocalizerConfig(),
    "thesis": LocalizerConfig(
        expansion="recursive",
        verify=VerifyConfig(method="ransac"),
        graph_winner="votes",
        inlier_power=2.0,
        neighbour_support=0.25,
        early_exit_inliers=0,
    ),
    "fast": LocalizerConfig(top_k=20, verify_top_n=15, expansion_extra=5),
}


@dataclass
class QueryFeatures:
    """One photo ready to localize: (n, 2) float32 keypoints, (n,) int32 words,
    (n, d) float32 projected descriptors, and its tf-idf vector."""

    keypoints: np.ndarray
    words: np.ndarray
    descriptors: np.ndarray
    vector: bow.SparseVector

    @property
    def n_keypoints(self) -> int:
        return int(self.keypoints.shape[0])


@dataclass
class Match:
    row: int
    tag: str
    similarity: float
    inliers: int | None


@dataclass
class ViewResult:
    """``fabmap`` (FAB-MAP scorer only): ``{"probability", "new_place", "best"}``, the
    posterior of the answer's place, of the new place, and the likeliest place."""

    tag: str | None
    place_scores: dict[str, float]
    matches: list[Match]
    evidence: confidence.Evidence
    verified: bool
    tests: dict[str, dict]
    timings_ms: dict[str, float]
    fabmap: dict | None = None


@dataclass
class SequenceResult:
    """``tag_scores``: for each tag the current view could be at, the total place score of
    the best path that puts it there (the answer's is the highest), so that a sequence's
    candidates rank by the evidence of every view, not the current one's alone."""

    tag: str | None
    view_tags: list[str | None]
    evidence: confidence.Evidence
    agreeing_views: int
    tag_scores: dict[str, float] = field(default_factory=dict)


def encode(index: MapIndex, keypoints: np.ndarray, raw_descriptors: np.ndarray, ef_search: int = 0) -> QueryFeatures:
    """Raw SIFT (n, 128) uint8 and (n, 2) keypoints -> ``QueryFeatures`` for ``index``.
    ``ef_search`` > 0 assigns words through the vocabulary's HNSW graph at that width
    (``vocabulary.Quantizer.assign``); 0 searches exactly."""
    rootsift = features.root_sift(raw_descriptors)
    words = index.quantizer.assign(rootsift, ef_search)
    return QueryFeatures(
        np.ascontiguousarray(keypoints, np.float32),
        words,
        index.projection.apply(rootsift),
        index.inverted.vectorize(words),
    )


def _stored_query(index: MapIndex, row: int) -> QueryFeatures:
    """A mapped image as a query (self-calibration): its stored words and descriptors."""
    words = index.words[row]
    return QueryFeatures(
        index.keypoints[row], words, unpack_codes(index.descriptors[row]), index.inverted.vectorize(words)
    )


def _top_rows(scores: np.ndarray, k: int, exclude: set[int] | None = None) -> np.ndarray:
    """Rows of the k best positive scores, best first; rows in ``exclude`` skipped."""
    valid = scores > 0
    n_valid = int(valid.sum())
    if n_valid == 0 or k <= 0:
        return np.zeros(0, np.int64)
    take = min(n_valid, k + (len(exclude) if exclude else 0))
    candidates = np.argpartition(-scores, take - 1)[:take] if take < scores.shape[0] else np.arange(scores.shape[0])
    candidates = candidates[valid[candidates]]
    candidates = candidates[np.argsort(-scores[candidates], kind="stable")]
    if exclude:
        candidates = np.array([r for r in candidates if int(r) not in exclude], np.int64)
    return candidates[:k]


def _mean_vector(vectors: Iterable[bow.SparseVector]) -> bow.SparseVector:
    words = np.concatenate([v.words for v in vectors])
    weights = np.concatenate([v.weights for v in vectors])
    if words.size == 0:
        return bow.SparseVector.empty()
    unique, inverse = np.unique(words, return_inverse=True)
    summed = np.bincount(inverse, weights=weights).astype(np.float32)
    norm = float(np.linalg.norm(summed))
    return bow.SparseVector(unique.astype(np.int32), summed / norm if norm else summed)


class _Verifier:
    """Runs the homography test on demand and remembers every result."""

    def __init__(self, index: MapIndex, query: QueryFeatures, config: VerifyConfig) -> None:
        self.index, self.query, self.config = index, query, config
        self.inliers: dict[int, int] = {}

    def check(self, rows: Iterable[int]) -> None:
        todo = [int(r) for r in rows if int(r) not in self.inliers]
        if not todo:
            return
        counts = verify_candidates(
            self.query.keypoints,
            self.query.descriptors,
            [self.index.keypoints[r] for r in todo],
            [self.index.descriptors[r] for r in todo],
            self.config,
            codes=True,
        )
        self.inliers.update(zip(todo, (int(c) for c in counts)))


def localize_view(
    index: MapIndex,
    query: QueryFeatures,
    tests: Iterable[str] = TESTS,
    config: LocalizerConfig = LocalizerConfig(),
    adjacent: Adjacency | None = None,
    exclude: set[int] | None = None,
    scorer: str = "tfidf",
) -> ViewResult:
    """Localize one view. ``exclude``: map rows to ignore (self-calibration).
    ``scorer``: "tfidf" or "fabmap" (``ValueError`` if the index has no FAB-MAP model)."""
    if scorer == "fabmap":
        return _localize_fabmap(index, query, set(tests), config)
    if scorer != "tfidf":
        raise ValueError(f"unknown scorer {scorer!r}")
    tests = set(tests)
    timings: dict[str, float] = {}
    report: dict[str, dict] = {}
    clock = time.perf_counter()

    scores = index.inverted.score(query.vector)
    ranked = _top_rows(scores, config.top_k, exclude)
    similarity = {int(r): float(scores[r]) for r in ranked}
    timings["rank"] = (time.perf_counter() - clock) * 1000

    use_homography = "homography" in tests
    by_similarity = orders_by_similarity(index, config)
    verifier = _Verifier(index, query, config.verify) if use_homography else None
    exited = False
    if verifier is not None:
        clock = time.perf_counter()
        exited = _verify_ranked(verifier, ranked, config, by_similarity)
        timings["homography"] = (time.perf_counter() - clock) * 1000

    def verified_rows() -> list[int]:
        """Images that pass the homography test, best first. When none does, the
        images with any inliers stand in as a guess: the answer then reads
        ``not_found`` but its candidate ranking is still the best available."""
        assert verifier is not None
        if by_similarity:
            ordered = sorted(verifier.inliers, key=lambda r: -similarity.get(r, 0.0))
        else:
            ordered = sorted(verifier.inliers, key=lambda r: (-verifier.inliers[r], -similarity.get(r, 0.0)))
        passed = [r for r in ordered if verifier.inliers[r] >= config.min_inliers]
        return passed or [r for r in ordered if verifier.inliers[r] > 0]

    candidates: list[int] = verified_rows() if verifier is not None else [int(r) for r in ranked]
    if verifier is not None:
        checked = len(verifier.inliers)
        passed = sum(1 for n in verifier.inliers.values() if n >= config.min_inliers)
        report["homography"] = {"checked": checked, "kept": passed, "rejected": checked - passed, "early_exit": exited}

    if "query_expansion" in tests and exited:
        report["query_expansion"] = {
            "mode": config.expansion,
            "seeds": 0,
            "added": 0,
            "rejected": 0,
            "skipped": f"an image of the top {config.early_exit_top} verified with "
            f"{config.early_exit_inliers} inliers or more",
        }
    elif "query_expansion" in tests and candidates:
        clock = time.perf_counter()
        kept = set(_expand(index, query, config, candidates, similarity, scores, verifier, exclude, report))
        # Re-read the verified rows (expansion verified new ones), keeping only what
        # expansion kept: recursive expansion drops rows that do not recur.
        candidates = (
            [r for r in verified_rows() if r in kept]
            if verifier is not None
            else [r for r in candidates if r in kept] + [r for r in kept if r not in set(candidates)]
        )
        timings["query_expansion"] = (time.perf_counter() - clock) * 1000
    elif "query_expansion" in tests:
        report["query_expansion"] = {
            "mode": config.expansion,
            "seeds": 0,
            "added": 0,
            "rejected": 0,
            "skipped": "no verified image to expand from",
        }

    inliers = verifier.inliers if verifier is not None else {}
    clock = time.perf_counter()
    # On a map whose inliers do not order its images, they do not weigh their votes either.
    place_votes = _votes(index, candidates, similarity, inliers, config, use_homography and not by_similarity)
    if "graph" in tests and place_votes:
        place_votes, candidates = _graph_test(index, place_votes, candidates, config, adjacent, report)
        tag = graph_answer(
            [index.tags[r] for r in candidates], place_votes, config.graph_winner if use_homography else "votes"
        )
        report["graph"]["winner"] = tag
    elif not candidates:
        tag = None
        if "graph" in tests:
            report["graph"] = {"skipped": "no verified image to vote"}
    elif use_homography:
        tag = index.tags[candidates[0]]
    else:
        tag = _majority(index, candidates[: config.vote_top], similarity)
    timings["decide"] = (time.perf_counter() - clock) * 1000

    place_scores = _place_scores(index, candidates, similarity, inliers, use_homography)
    evidence = _evidence(index, tag, candidates, similarity, inliers, place_votes, use_homography)
    matches = [
        Match(r, index.tags[r], similarity.get(r, float(scores[r])), inliers.get(r) if use_homography else None)
        for r in candidates[: config.verify_top_n]
    ]
    return ViewResult(tag, place_scores, matches, evidence, use_homography, report, timings)


def _verify_ranked(verifier: _Verifier, ranked: np.ndarray, config: LocalizerConfig, by_similarity: bool) -> bool:
    """Run the homography test on the top ``verify_top_n`` of ``ranked``, or only on the
    top ``early_exit_top`` when one of those reaches ``early_exit_inliers``; returns
    whether it stopped early. The best-ranked images come first because they are the
    likeliest to verify strongly."""
    first = config.early_exit_top
    if config.early_exit_inliers > 0 and not by_similarity and first < min(config.verify_top_n, len(ranked)):
        verifier.check(ranked[:first])
        if max(verifier.inliers.values(), default=0) >= config.early_exit_inliers:
            return True
    verifier.check(ranked[: config.verify_top_n])
    return False


def orders_by_similarity(index: MapIndex, config: LocalizerConfig) -> bool:
    """Whether verified images are ordered by similarity on this map (``verified_order``)."""
    if config.verified_order == "auto":
        return index.on_grid
    return config.verified_order == "similarity"


def _localize_fabmap(index: MapIndex, query: QueryFeatures, tests: set[str], config: LocalizerConfig) -> ViewResult:
    """FAB-MAP ranking of places, then (optionally) the homography test on their images.

    Candidates: the images of the places in posterior order, each place's images in
    tf-idf order, ``top_k`` in all. With the homography test the answer is the
    likeliest place that has a verified image; without it, the likeliest place.
    """
    if index.fabmap is None:
        raise ValueError("this index has no FAB-MAP model; train the building again")
    timings: dict[str, float] = {}
    report: dict[str, dict] = {}
    clock = time.perf_counter()
    posterior = index.fabmap.posterior_leaving_out(query.words, index.fabmap_tags)
    known, new_place = posterior[:-1], float(posterior[-1])
    # A FAB-MAP place is a tag or a single image; a tag's probability sums its places.
    probability_of: dict[str, float] = {}
    for label, p in zip(index.fabmap_tags, known.tolist(), strict=True):
        probability_of[label] = probability_of.get(label, 0.0) + p
    tag_order = sorted(probability_of, key=lambda t: -probability_of[t])
    scores = index.inverted.score(query.vector)
    rows_of: dict[str, list[int]] = {}
    for row, tag in enumerate(index.tags):
        rows_of.setdefault(tag, []).append(row)
    ranked: list[int] = []
    for place in tag_order:
        if len(ranked) >= config.top_k:
            break
        rows = sorted(rows_of.get(place, ()), key=lambda r: -scores[r])
        ranked.extend(rows[: config.top_k - len(ranked)])
    similarity = {r: float(scores[r]) for r in ranked}
    timings["rank"] = (time.perf_counter() - clock) * 1000
    place_scores = {t: probability_of[t] for t in tag_order if probability_of[t] > 1e-6}
    for skipped in (test for test in TESTS if test not in FABMAP_TESTS):
        if skipped in tests:
            report[skipped] = {"skipped": "not used with the fabmap scorer"}

    use_homography = "homography" in tests
    inliers: dict[int, int] = {}
    if use_homography:
        clock = time.perf_counter()
        verifier = _Verifier(index, query, config.verify)
        verifier.check(ranked[: config.verify_top_n])
        inliers = verifier.inliers
        timings["homography"] = (time.perf_counter() - clock) * 1000
        passed = [r for r in ranked if inliers.get(r, 0) >= config.min_inliers]
        report["homography"] = {"checked": len(inliers), "kept": len(passed), "rejected": len(inliers) - len(passed)}
        verified_tags = {index.tags[r] for r in passed}
        tag = next((t for t in tag_order if t in verified_tags), None)
        candidates = sorted(passed, key=lambda r: (-probability_of[index.tags[r]], -inliers[r]))
        # The sequence test and a sequence's probability read these: a place no view of it
        # verified must not win the path, as it cannot win a single view.
        place_scores = {t: p for t, p in place_scores.items() if t in verified_tags}
    else:
        tag = tag_order[0] if tag_order else None
        candidates = ranked
    best = tag_order[0] if tag_order else None
    fabmap_report = {"probability": probability_of.get(tag, 0.0) if tag else 0.0, "new_place": new_place, "best": best}
    report["fabmap"] = {**fabmap_report, "places": len(index.fabmap_tags)}
    same = [r for r in candidates if index.tags[r] == tag]
    evidence = confidence.Evidence(
        best_inliers=float(max((inliers.get(r, 0) for r in same), default=0)),
        second_inliers=float(max((inliers.get(r, 0) for r in inliers if index.tags[r] != tag), default=0)),
        vote_share=fabmap_report["probability"],
        top_similarity=max((similarity[r] for r in same), default=0.0),
        second_similarity=max((similarity[r] for r in similarity if index.tags[r] != tag), default=0.0),
        views=1,
    )
    matches = [
        Match(r, index.tags[r], similarity[r], inliers.get(r) if use_homography else None)
        for r in candidates[: config.verify_top_n]
    ]
    return ViewResult(tag, place_scores, matches, evidence, use_homography, report, timings, fabmap_report)


def fabmap_decide(probability: float, has_tag: bool, threshold: float) -> tuple[str, float]:
    """FAB-MAP's own rule: ``localized`` when the place's posterior reaches
    ``threshold`` (the paper's 0.9), else ``not_found``; the posterior is the confidence."""
    if not has_tag:
        return "not_found", 0.0
    return ("localized" if probability >= threshold else "not_found"), float(probability)


def _expand(
    index: MapIndex,
    query: QueryFeatures,
    config: LocalizerConfig,
    candidates: list[int],
    similarity: dict[int, float],
    scores: np.ndarray,
    verifier: _Verifier | None,
    exclude: set[int] | None,
    report: dict[str, dict],
) -> list[int]:
    seeds = candidates[: config.expansion_top]
    if config.expansion == "recursive":
        # The thesis: query again with each top result; keep what recurs.
        counts: dict[int, int] = {r: 1 for r in candidates[: config.top_k]}
        for seed in seeds:
            seed_scores = index.inverted.score(_image_vector(index, seed))
            for r in _top_rows(seed_scores, config.top_k, exclude):
                counts[int(r)] = counts.get(int(r), 0) + 1
                similarity.setdefault(int(r), float(scores[r]))
        recurring = [r for r, c in counts.items() if c >= 2]
        new = [r for r in recurring if r not in set(candidates)]
        if verifier is not None:
            verifier.check(new[: config.expansion_extra])
        kept = [r for r in candidates if counts.get(r, 0) >= 2] + [r for r in new[: config.expansion_extra]]
        report["query_expansion"] = {
            "mode": "recursive",
            "seeds": len(seeds),
            "added": len(new[: config.expansion_extra]),
            "rejected": len(candidates) - len([r for r in candidates if counts.get(r, 0) >= 2]),
        }
        return kept if verifier is not None else sorted(kept, key=lambda r: -similarity.get(r, 0.0))
    expanded = _mean_vector([query.vector] + [_image_vector(index, r) for r in seeds])
    expanded_scores = index.inverted.score(expanded)
    fresh = [int(r) for r in _top_rows(expanded_scores, config.top_k, exclude) if int(r) not in similarity]
    fresh = fresh[: config.expansion_extra]
    for r in fresh:
        similarity[r] = float(scores[r])
    if verifier is not None:
        verifier.check(fresh)
    report["query_expansion"] = {"mode": "average", "seeds": len(seeds), "added": len(fresh), "rejected": 0}
    if verifier is not None:
        return candidates + fresh
    merged = {r: max(similarity.get(r, 0.0), float(expanded_scores[r])) for r in candidates + fresh}
    return sorted(merged, key=lambda r: -merged[r])


def _image_vector(index: MapIndex, row: int) -> bow.SparseVector:
    return index.inverted.image_vector(row)


def _votes(
    index: MapIndex,
    rows: list[int],
    similarity: dict[int, float],
    inliers: dict[int, int],
    config: LocalizerConfig,
    use_homography: bool,
) -> dict[str, float]:
    votes: dict[str, float] = {}
    for r in rows:
        if use_homography:
            weight = float(inliers.get(r, 0)) ** config.inlier_power * max(similarity.get(r, 0.0), 1e-3)
        else:
            weight = similarity.get(r, 0.0)
        votes[index.tags[r]] = votes.get(index.tags[r], 0.0) + weight
    return votes


def _graph_test(
    index: MapIndex,
    votes: dict[str, float],
    rows: list[int],
    config: LocalizerConfig,
    adjacent: Adjacency | None,
    report: dict[str, dict],
) -> tuple[dict[str, float], list[int]]:
    supported = dict(votes)
    if adjacent is not None and config.neighbour_support > 0:
        for tag in votes:
            supported[tag] += config.neighbour_support * sum(
                v for t, v in votes.items() if t != tag and adjacent(tag, t)
            )
    total = sum(supported.values()) or 1.0
    keep_tags = {t for t, v in supported.items() if v / total >= config.graph_min_share}
    winner = max(supported, key=supported.get)
    keep_tags.add(winner)
    kept_rows = [r for r in rows if index.tags[r] in keep_tags]
    report["graph"] = {
        "kept_tags": sorted(keep_tags),
        "rejected_tags": sorted(set(votes) - keep_tags),
        "rejected_images": len(rows) - len(kept_rows),
    }
    return {t: v for t, v in supported.items() if t in keep_tags}, kept_rows


def graph_answer(kept_tags_best_first: list[str], votes: dict[str, float], winner: str) -> str:
    """The place after the graph test. ``kept_tags_best_first``: the tag of each kept
    image, best verified first (``verified_order``); ``votes``: the kept tags' supported votes (not empty).
    ``"votes"`` answers the vote winner; ``"best_image"`` the best kept image's tag,
    because summed votes favour a place with many look-alike images over the one
    image that verifies best (stride split, ``bench/graph_variants.py``)."""
    if winner == "best_image" and kept_tags_best_first:
        return kept_tags_best_first[0]
    return max(votes, key=votes.get)


def _majority(index: MapIndex, rows: list[int], similarity: dict[int, float]) -> str | None:
    if not rows:
        return None
    votes: dict[str, float] = {}
    for r in rows:
        # Ties between equally frequent tags go to the more similar images.
        votes[index.tags[r]] = votes.get(index.tags[r], 0.0) + 1.0 + 1e-3 * similarity.get(r, 0.0)
    return max(votes, key=votes.get)


def _place_scores(
    index: MapIndex, rows: list[int], similarity: dict[int, float], inliers: dict[int, int], use_homography: bool
) -> dict[str, float]:
    """Per place: its best image's inlier count (or similarity without homography)."""
    scores: dict[str, float] = {}
    for r in rows:
        value = float(inliers.get(r, 0)) if use_homography else similarity.get(r, 0.0)
        scores[index.tags[r]] = max(scores.get(index.tags[r], 0.0), value)
    return dict(sorted(scores.items(), key=lambda kv: -kv[1]))


def _evidence(
    index: MapIndex,
    tag: str | None,
    rows: list[int],
    similarity: dict[int, float],
    inliers: dict[int, int],
    votes: dict[str, float],
    use_homography: bool,
) -> confidence.Evidence:
    if tag is None:
        best_other = max((similarity.get(r, 0.0) for r in similarity), default=0.0)
        return confidence.Evidence(second_inliers=max(inliers.values(), default=0), second_similarity=best_other)
    same_tag = [r for r in similarity if index.tags[r] == tag]
    other_tag = [r for r in similarity if index.tags[r] != tag]
    total_votes = sum(votes.values())
    return confidence.Evidence(
        best_inliers=float(max((inliers.get(r, 0) for r in same_tag), default=0)) if use_homography else 0.0,
        second_inliers=float(max((inliers.get(r, 0) for r in other_tag), default=0)) if use_homography else 0.0,
        vote_share=votes.get(tag, 0.0) / total_votes if total_votes > 0 else 0.0,
        top_similarity=max((similarity[r] for r in same_tag), default=0.0),
        second_similarity=max((similarity[r] for r in other_tag), default=0.0),
        views=1,
    )


#: Relative to the largest place score of a sequence: how much staying at a place is
#: preferred to moving when two paths score the same (``combine_sequence``).
_STAY_TIE_BREAK = 1e-9


def combine_sequence(views: list[ViewResult], adjacent: Adjacency | None) -> SequenceResult:
    """Combine views (current first, then earlier ones, most recent first).

    Viterbi over place tags: a view's score for a tag is its place score there (0 if
    unseen); consecutive views must be at the same or adjacent places. Of equal paths,
    the one that moves least wins. The answer is the current view's tag on the best path.
    """
    tags = sorted({t for v in views for t in v.place_scores})
    if not tags:
        return SequenceResult(None, [None] * len(views), confidence.Evidence(views=len(views)), 0)
    n_tags = len(tags)
    allowed = np.eye(n_tags, dtype=bool)
    if adjacent is not None:
        for i in range(n_tags):
            for j in range(i + 1, n_tags):
                if adjacent(tags[i], tags[j]):
                    allowed[i, j] = allowed[j, i] = True
    emission = np.array([[v.place_scores.get(t, 0.0) for t in tags] for v in views], np.float64)
    # Of paths with equal totals, one that stays at a place wins over one that moves: a view
    # that saw nothing (a blank photo) sits where the view next to it in time is, not at
    # whichever neighbouring tag sorts first. The bonus is far below any real difference.
    stay = np.eye(n_tags) * (_STAY_TIE_BREAK * max(1.0, float(np.abs(emission).max())))
    # Backward pass from the oldest view: best[i] = best total of views k.. given view k at tag i.
    best = emission[-1].copy()
    choices: list[np.ndarray] = []
    for k in range(len(views) - 2, -1, -1):
        options = np.where(allowed, best[np.newaxis, :] + stay, -np.inf)
        choice = options.argmax(axis=1)
        best = emission[k] + options.max(axis=1)
        choices.append(choice)
    choices.reverse()

    def path_from(first: int) -> list[int]:
        """The best path that puts the current view at tag ``first``."""
        path = [first]
        for choice in choices:
            path.append(int(choice[path[-1]]))
        return path

    start = int(best.argmax())
    view_tags = [tags[i] for i in path_from(start)]
    # Each path's total without the tie-break bonus.
    tag_scores = {tags[i]: float(sum(emission[k, t] for k, t in enumerate(path_from(i)))) for i in range(n_tags)}
    total = tag_scores[tags[start]]
    others = [float(best[i]) for i in range(n_tags) if i != start]
    second_total = max(others, default=0.0)
    n = len(views)
    current = views[0].evidence
    agreeing = sum(
        1
        for v in views
        if v.tag is not None and (v.tag == view_tags[0] or (adjacent and adjacent(v.tag, view_tags[0])))
    )
    evidence = confidence.Evidence(
        best_inliers=total / n if views[0].verified else 0.0,
        second_inliers=second_total / n if views[0].verified else 0.0,
        vote_share=agreeing / n,
        top_similarity=current.top_similarity,
        second_similarity=current.second_similarity,
        views=n,
    )
    if not views[0].verified:
        evidence.top_similarity = total / n
        evidence.second_similarity = second_total / n
    return SequenceResult(view_tags[0], view_tags, evidence, agreeing, {t: v for t, v in tag_scores.items() if v > 0})


#: The inlier floor of every place before floors were set per place from look-alikes
#: (chosen on ie-tower-dev; README, "Status thresholds"): the default floor of a place
#: the look-alike probes did not cover (``localized_floor``).
LEGACY_LOCALIZED_MIN_INLIERS = 34.0


def decide(
    evidence: confidence.Evidence,
    verified: bool,
    has_tag: bool,
    calibration: dict,
    min_inliers: int,
    localized_at: float,
    not_found_below: float,
    tag: str | None = None,
    localized_min_inliers: float = 0.0,
    unverified_localized_at: float | None = None,
    look_alike_percentile: float = 75.0,
    unprobed_min_inliers: float = LEGACY_LOCALIZED_MIN_INLIERS,
) -> tuple[str, float]:
    """Status and calibrated confidence for an answer.

    ``not_found`` when nothing was verified (or, without the homography test, the
    confidence is under ``not_found_below``); ``localized`` at ``localized_at`` or
    more, and, when the homography test ran, with the answer's best inliers (a
    sequence's: their mean over the views) at ``localized_floor(calibration, tag,
    localized_min_inliers, look_alike_percentile, unprobed_min_inliers)`` or more;
    ``uncertain`` otherwise.
    Without the homography test there are no inliers to floor, so
    ``unverified_localized_at`` (when given) replaces ``localized_at``.

    The inlier floor is there because the confidence model is fitted on the map's own
    images, whose views the map nearly always holds. A view of an unmapped wing that
    matches the same wing on another, identical floor gets a few dozen inliers, which
    the model reads as a safe answer; on ie-tower-dev's held-out walks such answers had
    22-47 inliers, against a median of 74 for the right stride answers. How many depends
    on the place (stairs and lifts look alike on every floor, a lobby does not), so the
    floor is set per place from the map's own look-alikes.
    """
    if not has_tag:
        return "not_found", 0.0
    kind = "verified" if verified else "unverified"
    fitted = (calibration or {}).get(kind)
    if fitted and len(fitted.get("weights", ())) != len(confidence.FEATURE_NAMES):
        # Fitted by an older release with other features: the default still answers
        # (the building reports that a retrain is advisable).
        fitted = None
    model = fitted or confidence.DEFAULT_CALIBRATION[kind]
    if fitted and tag is not None:
        reliability = fitted.get("place_reliability", {})
        evidence = replace(evidence, place_reliability=reliability.get(tag, fitted.get("positive_rate", 0.5)))
    p = float(confidence.predict(model, confidence.feature_vector(evidence))[0])
    floor = localized_floor(calibration, tag, localized_min_inliers, look_alike_percentile, unprobed_min_inliers)
    return status_for(
        p, verified, evidence.best_inliers, min_inliers, localized_at, not_found_below, floor, unverified_localized_at
    ), p


def localized_floor(
    calibration: dict | None,
    tag: str | None,
    base: float,
    percentile: float,
    unprobed: float = LEGACY_LOCALIZED_MIN_INLIERS,
) -> float:
    """The best inliers an answer naming ``tag`` needs to be ``localized``.

    ``calibration["look_alikes"]`` (from ``self_calibrate``) holds, for each place of
    the map, the best inliers of the wrong answers that named it while the walk of the
    photo asked was hidden: how much evidence a view of somewhere else can carry for
    that place. The floor is their ``percentile`` plus one, and never under ``base``.
    A place no hidden walk was mistaken for gets ``base``. A place the probes did not
    cover (a calibration without them: an older index, or a map of a single walk, where
    hiding the walk leaves nothing to ask; or a place added after the calibration) gets
    ``max(base, unprobed)``, since nothing is known of its look-alikes. ``base`` 0 turns
    every floor off.
    """
    if base <= 0:
        return 0.0
    look_alikes = (calibration or {}).get("look_alikes")
    if not isinstance(look_alikes, dict) or tag is None or tag not in look_alikes:
        return float(max(base, unprobed))
    counts = look_alikes[tag]
    if not counts:
        return float(base)
    return max(float(base), float(np.percentile(np.asarray(counts, np.float64), percentile)) + 1.0)


def status_for(
    p: float,
    verified: bool,
    best_inliers: float,
    min_inliers: int,
    localized_at: float,
    not_found_below: float,
    localized_min_inliers: float = 0.0,
    unverified_localized_at: float | None = None,
) -> str:
    """The status of an answer (it has a tag) with confidence ``p``; the rule ``decide``
    states. Benches re-derive statuses under other thresholds with it."""
    if verified and best_inliers < min_inliers:
        return "not_found"
    if not verified and p < not_found_below:
        return "not_found"
    if verified:
        sure = p >= localized_at and best_inliers >= localized_min_inliers
    else:
        sure = p >= (localized_at if unverified_localized_at is None else unverified_localized_at)
    return "localized" if sure else "uncertain"


def _neighbourhood(index: MapIndex, row: int, frames: int | None) -> set[int]:
    """Rows to hide when mapped image ``row`` plays a query: itself and its walk
    neighbours within ``frames`` positions (the whole walk when ``frames`` is None)."""
    walk, order = index.walks[row], index.orders[row]
    if walk is None:
        return {row}
    hidden = set()
    for r, (w, o) in enumerate(zip(index.walks, index.orders)):
        if w != walk:
            continue
        if frames is None or o is None or order is None or abs(o - order) <= frames:
            hidden.add(r)
    hidden.add(row)
    return hidden


#: The tests a self-calibration sample and a look-alike probe are answered with.
CALIBRATION_TESTS = ("homography", "query_expansion", "graph")


@dataclass(frozen=True)
class CalibrationSampling:
    """How ``self_calibrate`` draws the map's own images as queries.

    ``samples`` single images and ``sequences`` short walks, drawn with ``seed``. Each
    sample hides itself and its walk neighbours within ``neighbour_frames`` (a new
    photo of a mapped view); a share ``unseen_share`` hides its whole walk instead (a
    view the map may not hold).

    Until the status gained its inlier floor (``localized_min_inliers``) the defaults
    were 300 samples, 100 sequences and a quarter unseen, to keep held-out walks'
    confident wrong answers down; the floor does that now. ``bench/calibration_sampling.py``
    on ie-tower-dev: a quarter unseen left the stride split's mid confidences too low
    (ECE 0.070-0.086 over three seeds); 15 % with twice the samples gave 0.042-0.049,
    with held-out walks still at most 2.1 % localized and wrong (README, "Confidence
    calibration").

    ``walk_probes``: the look-alike probes (``localized_floor``). Each walk is hidden in
    turn and up to this many of its frames, evenly spaced, are asked of the rest of the
    map; 0 skips them.
    """

    samples: int = 600
    sequences: int = 200
    seed: int = 0
    neighbour_frames: int = 0
    unseen_share: float = 0.15
    walk_probes: int = 8

    def to_dict(self) -> dict:
        return asdict(self)


# What indexes trained before the sampling was recorded with them were fitted with.
UNRECORDED_CALIBRATION_SAMPLING = CalibrationSampling(samples=300, sequences=100, unseen_share=0.25)


def self_calibrate(
    index: MapIndex,
    adjacent: Adjacency | None,
    config: LocalizerConfig = LocalizerConfig(),
    sampling: CalibrationSampling = CalibrationSampling(),
    progress: Callable[[float], None] | None = None,
    samples_out: dict[str, list[tuple[confidence.Evidence, str, bool]]] | None = None,
) -> dict:
    """Fit the confidence models on the map itself.

    Mapped images play queries with themselves (and their walk neighbours within
    ``sampling.neighbour_frames``) hidden: a new photo of a mapped view. A share
    ``sampling.unseen_share`` of them has its whole walk hidden instead: a view the
    map may not contain, right only if another walk filmed the same place. Short
    walks of three such images, five frames apart, calibrate sequences. Returns
    ``{"verified": model, "unverified": model, "samples": n, "sampling": dict,
    "answered": {kind: n}, "right": {kind: n}}``; a model is left out when there is too
    little data (``confidence.fit``: fewer than ``MIN_FIT_SAMPLES`` answers, or all of them
    right or all wrong), and the default is used instead. A map with one image of each
    place has no right answer: the image asked is hidden, and its place with it.
    With two walks or more and ``sampling.walk_probes``, ``"look_alikes"`` is
    ``look_alike_inliers``'s answer. ``samples_out``, when given, receives the samples
    each model was fitted on, as ``{"verified": [(evidence, answered tag, right)],
    "unverified": [...]}``, for benches that refit them.
    """
    neighbour_frames, unseen_share = sampling.neighbour_frames, sampling.unseen_share
    rng = np.random.default_rng(sampling.seed)
    n = index.size
    if n < 4:
        # Too small to draw from: recorded as no answers, so the building says "map more
        # images", not that an older release made its index.
        nothing = {"verified": 0, "unverified": 0}
        return {"samples": 0, "sampling": sampling.to_dict(), "answered": dict(nothing), "right": dict(nothing)}
    rows = rng.choice(n, size=min(sampling.samples, n), replace=False)
    by_walk: dict[str, list[tuple[int, int]]] = {}
    for r, (w, o) in enumerate(zip(index.walks, index.orders)):
        if w is not None and o is not None:
            by_walk.setdefault(w, []).append((o, r))
    order_lookup = {w: dict(items) for w, items in by_walk.items()}
    verified_samples: list[tuple[confidence.Evidence, str, bool]] = []
    plain_samples: list[tuple[confidence.Evidence, str, bool]] = []
    probes = _walk_probes(index, sampling.walk_probes)
    total_work = len(rows) + sampling.sequences + sum(len(p) for _, p in probes)
    for i, row in enumerate(rows):
        row = int(row)
        hide_walk = index.walks[row] is not None and rng.random() < unseen_share
        hidden = _neighbourhood(index, row, None if hide_walk else neighbour_frames)
        query = _stored_query(index, row)
        truth = index.tags[row]
        for tests, samples in ((CALIBRATION_TESTS, verified_samples), (("graph",), plain_samples)):
            result = localize_view(index, query, tests, config, adjacent, hidden)
            if result.tag is not None:
                samples.append((result.evidence, result.tag, result.tag == truth))
        if progress and i % 20 == 0:
            progress(i / total_work)
    walks_with_room = [w for w, items in by_walk.items() if len(items) >= 11]
    for j in range(sampling.sequences if walks_with_room else 0):
        walk = walks_with_room[int(rng.integers(len(walks_with_room)))]
        items = sorted(by_walk[walk])
        o, row = items[int(rng.integers(10, len(items)))]
        views = [row] + [order_lookup[walk].get(o - 5 * k) for k in (1, 2)]
        if any(v is None for v in views):
            continue
        hide_walk = rng.random() < unseen_share
        hidden: set[int] = set()
        for v in views:
            hidden |= _neighbourhood(index, int(v), None if hide_walk else neighbour_frames)
        results = [
            localize_view(index, _stored_query(index, int(v)), CALIBRATION_TESTS, config, adjacent, hidden)
            for v in views
        ]
        combined = combine_sequence(results, adjacent)
        if combined.tag is not None:
            verified_samples.append((combined.evidence, combined.tag, combined.tag == index.tags[row]))
        if progress and j % 20 == 0:
            progress((len(rows) + j) / total_work)
    out: dict = {
        "samples": len(verified_samples) + len(plain_samples),
        "sampling": sampling.to_dict(),
        "answered": {"verified": len(verified_samples), "unverified": len(plain_samples)},
        "right": {
            "verified": int(sum(ok for _, _, ok in verified_samples)),
            "unverified": int(sum(ok for _, _, ok in plain_samples)),
        },
    }
    if samples_out is not None:
        samples_out.update(verified=verified_samples, unverified=plain_samples)
    for kind, samples in (("verified", verified_samples), ("unverified", plain_samples)):
        model = fit_with_reliability(samples)
        if model:
            out[kind] = model
    if len(probes) >= 2:
        done = len(rows) + sampling.sequences

        def tick(k: int) -> None:
            if progress and k % 20 == 0:
                progress((done + k) / total_work)

        out["look_alikes"] = look_alike_inliers(index, adjacent, config, probes, tick)
    return out


def _walk_probes(index: MapIndex, per_walk: int) -> list[tuple[str, list[int]]]:
    """``(walk, rows to ask)`` for every walk of the map: up to ``per_walk`` of its rows,
    evenly spaced along the walk."""
    if per_walk <= 0:
        return []
    by_walk: dict[str, list[int]] = {}
    for r, walk in enumerate(index.walks):
        if walk is not None:
            by_walk.setdefault(walk, []).append(r)
    probes = []
    for walk, rows in by_walk.items():
        rows.sort(key=lambda r: (index.orders[r] if index.orders[r] is not None else -1, r))
        picks = sorted({rows[int(i)] for i in np.linspace(0, len(rows) - 1, min(per_walk, len(rows)))})
        probes.append((walk, picks))
    return probes


def look_alike_inliers(
    index: MapIndex,
    adjacent: Adjacency | None,
    config: LocalizerConfig,
    probes: list[tuple[str, list[int]]],
    tick: Callable[[int], None] | None = None,
) -> dict[str, list[int]]:
    """For each place of the map, the best inliers of every wrong answer that named it
    while a probe's whole walk was hidden (homography, query expansion and the graph
    test), sorted; places never named wrongly get an empty list.

    A walk films places the rest of the map may not hold, and the identical wings of
    other floors then answer for them. On ie-tower-dev's held-out walks, most confident
    wrong answers named one such place (floor 9's hallway, for the hallways of other
    floors), which the sampled self-localization had found reliable.
    """
    found: dict[str, list[int]] = {tag: [] for tag in index.tags}
    k = 0
    for _, rows in probes:
        hidden = _neighbourhood(index, rows[0], None)  # the probe's whole walk
        for row in rows:
            result = localize_view(index, _stored_query(index, row), CALIBRATION_TESTS, config, adjacent, hidden)
            if result.tag is not None and result.tag != index.tags[row]:
                found[result.tag].append(int(result.evidence.best_inliers))
            if tick:
                tick(k)
            k += 1
    return {tag: sorted(counts) for tag, counts in found.items()}


def fit_with_reliability(
    samples: list[tuple[confidence.Evidence, str, bool]],
    prior_weight: float = 5.0,
    extra_features: Callable[[confidence.Evidence, str], Iterable[float]] | None = None,
) -> dict:
    """Fit the logistic model, with each place's reliability as a feature.

    A place's reliability is its answers' success rate, shrunk toward the overall
    rate by ``prior_weight`` pseudo-answers; each sample sees it computed without
    itself (leave one out), so the feature cannot simply echo the label.
    ``extra_features(evidence, tag)``, when given, appends features to each sample's
    row: benches try features this way, and ``decide`` reads only models of
    ``confidence.FEATURE_NAMES``.
    """
    if not samples:
        return {}
    overall = float(np.mean([ok for _, _, ok in samples]))
    right: dict[str, int] = {}
    seen: dict[str, int] = {}
    for _, tag, ok in samples:
        seen[tag] = seen.get(tag, 0) + 1
        right[tag] = right.get(tag, 0) + int(ok)
    features_rows = []
    for evidence, tag, ok in samples:
        loo = (right[tag] - int(ok) + prior_weight * overall) / (seen[tag] - 1 + prior_weight)
        row = confidence.feature_vector(replace(evidence, place_reliability=loo))
        if extra_features is not None:
            row = np.concatenate([row, np.asarray(list(extra_features(evidence, tag)), np.float64)])
        features_rows.append(row)
    model = confidence.fit(np.array(features_rows), np.array([ok for _, _, ok in samples]))
    if model:
        model["place_reliability"] = {
            tag: round((right[tag] + prior_weight * overall) / (seen[tag] + prior_weight), 4) for tag in seen
        }
    return model


def with_overrides(config: LocalizerConfig, **changes: object) -> LocalizerConfig:
    """A copy of ``config`` with some fields changed (settings, ablations)."""
    return replace(config, **changes)
