"""Localization of one photo or a short sequence against a ``MapIndex``.

Stages, each switchable for ablations (``TESTS``), one module each:

1. rank (``ranking``): tf-idf cosine over the inverted file (always on);
2. ``homography`` (``verify``): ratio-test matching and a RANSAC homography for the top
   ``verify_top_n``; images under ``min_inliers`` are rejected, and the others are
   ordered by inliers (by similarity on a map of tiny frames: ``verified_order``).
   The top ``early_exit_top`` go first: when one reaches ``early_exit_inliers``, the
   others are not verified and query expansion is skipped;
3. ``query_expansion`` (``expansion``): ``average`` or ``recursive``;
4. ``graph`` (``graph_test``): a vote over place tags; minority tags are rejected;
5. ``sequence`` (``sequence``): a Viterbi pass over the building graph combines the
   views of a short walk.

This module holds the configuration (``LocalizerConfig``, ``PRESETS``) and runs the
single-view stages in order (``localize_view``). The status rule is ``status``, the
self-calibration ``calibration``.

Without ``graph`` the place is the best verified image's tag (or, without
``homography`` either, the majority tag among the top ranked images: the thesis's
baseline). Arrays in, dataclasses out: no database, no HTTP.

``scorer="fabmap"`` replaces stage 1 with the FAB-MAP posterior over places (tags)
plus a new place (``MapIndex.fabmap``): candidates are the images of the likeliest
places, the homography test can follow, and the answer carries the posterior as its
probability (``status.fabmap_decide``). Query expansion and the graph test belong to the
tf-idf ranking and are skipped.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from app.vision import confidence
from app.vision.expansion import expand
from app.vision.graph_test import Adjacency, graph_answer, graph_test, weighted_votes
from app.vision.map_index import MapIndex
from app.vision.ranking import QueryFeatures, majority_tag, top_rows
from app.vision.status import StatusConfig
from app.vision.verify import VerifyConfig, verify_candidates

__all__ = [
    "TESTS",
    "FABMAP_TESTS",
    "SCORERS",
    "LocalizerConfig",
    "PRESETS",
    "with_overrides",
    "Match",
    "ViewResult",
    "localize_view",
    "orders_by_similarity",
]

TESTS = ("homography", "query_expansion", "graph", "sequence")
#: The tests that run with the FAB-MAP scorer, which ranks places itself.
FABMAP_TESTS = ("homography", "sequence")
SCORERS = ("tfidf", "fabmap")
EXPANSIONS = ("average", "recursive")
GRAPH_WINNERS = ("votes", "best_image")
VERIFIED_ORDERS = ("auto", "inliers", "similarity")


@dataclass(frozen=True)
class LocalizerConfig:
    top_k: int = 30
    verify_top_n: int = 30
    min_inliers: int = 12
    expansion: str = "average"
    expansion_top: int = 5
    expansion_extra: int = 10
    vote_top: int = 5
    # The graph test's defaults were measured on ie-tower-dev (docs/decisions/0028): the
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
    # all 30 and expanding gave (docs/decisions/0018-early-exit.md). Not on a map whose
    # verified images are ordered by similarity: there inliers do not choose the answer.
    early_exit_top: int = 5
    early_exit_inliers: int = 40
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    # Applied to each answer, not to what the map's calibration learnt: left out of ``to_dict``,
    # the configuration an index records its calibration with.
    status: StatusConfig = field(default_factory=StatusConfig)
    # A photo's descriptors get their visual words through an HNSW graph over the vocabulary at
    # this beam width (0 = exact search, as the map's images). At 16 it agreed with exact search
    # on 99.77 % of ie-tower-dev query descriptors for half the CPU (README, "Localization
    # speed"). How photos are described, not calibrated: left out of ``to_dict`` too.
    query_ef_search: int = 16

    def __post_init__(self) -> None:
        if self.expansion not in EXPANSIONS:
            # Unchecked, any other word ran the average expansion under the typo's name.
            raise ValueError(f"expansion must be one of {EXPANSIONS}, not {self.expansion!r}")
        if self.graph_winner not in GRAPH_WINNERS:
            raise ValueError(f"graph_winner must be one of {GRAPH_WINNERS}, not {self.graph_winner!r}")
        if self.verified_order not in VERIFIED_ORDERS:
            raise ValueError(f"verified_order must be one of {VERIFIED_ORDERS}, not {self.verified_order!r}")
        if not 0 <= self.query_ef_search <= 4096:
            raise ValueError(f"query_ef_search must be from 0 to 4096, not {self.query_ef_search!r}")
        if self.early_exit_top < 1 or self.early_exit_inliers < 0:
            raise ValueError(
                f"early_exit_top must be at least 1 and early_exit_inliers at least 0, not "
                f"{self.early_exit_top!r} and {self.early_exit_inliers!r}"
            )

    def to_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k not in _NOT_RECORDED}


#: ``LocalizerConfig`` fields applied to each photo or answer, not recorded with a calibration.
_NOT_RECORDED = ("status", "query_ef_search")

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


def with_overrides(config: LocalizerConfig, **changes: Any) -> LocalizerConfig:
    """A copy of ``config`` with some fields changed (settings, ablations)."""
    return replace(config, **changes)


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


class Verifier:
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
    ranked = top_rows(scores, config.top_k, exclude)
    similarity = {int(r): float(scores[r]) for r in ranked}
    timings["rank"] = (time.perf_counter() - clock) * 1000

    use_homography = "homography" in tests
    by_similarity = orders_by_similarity(index, config)
    verifier = Verifier(index, query, config.verify) if use_homography else None
    exited = False
    if verifier is not None:
        clock = time.perf_counter()
        exited = _verify_ranked(verifier, ranked, config, by_similarity)
        timings["homography"] = (time.perf_counter() - clock) * 1000

    def verified_rows() -> list[int]:
        assert verifier is not None
        return _verified_rows(verifier.inliers, similarity, config.min_inliers, by_similarity)

    candidates: list[int] = verified_rows() if verifier is not None else [int(r) for r in ranked]
    if verifier is not None:
        checked = len(verifier.inliers)
        passed = sum(1 for n in verifier.inliers.values() if n >= config.min_inliers)
        report["homography"] = {"checked": checked, "kept": passed, "rejected": checked - passed, "early_exit": exited}

    if "query_expansion" in tests and exited:
        report["query_expansion"] = _expansion_skipped(
            config,
            f"an image of the top {config.early_exit_top} verified with {config.early_exit_inliers} inliers or more",
        )
    elif "query_expansion" in tests and candidates:
        clock = time.perf_counter()
        kept = set(expand(index, query, config, candidates, similarity, scores, verifier, exclude, report))
        # Re-read the verified rows (expansion verified new ones), keeping only what
        # expansion kept: recursive expansion drops rows that do not recur.
        candidates = (
            [r for r in verified_rows() if r in kept]
            if verifier is not None
            else [r for r in candidates if r in kept] + [r for r in kept if r not in set(candidates)]
        )
        timings["query_expansion"] = (time.perf_counter() - clock) * 1000
    elif "query_expansion" in tests:
        report["query_expansion"] = _expansion_skipped(config, "no verified image to expand from")

    inliers = verifier.inliers if verifier is not None else {}
    clock = time.perf_counter()
    # On a map whose inliers do not order its images, they do not weigh their votes either.
    place_votes = weighted_votes(index, candidates, similarity, inliers, config, use_homography and not by_similarity)
    tag, place_votes, candidates = _decide_place(
        index, "graph" in tests, place_votes, candidates, similarity, config, adjacent, use_homography, report
    )
    timings["decide"] = (time.perf_counter() - clock) * 1000

    place_scores = _place_scores(index, candidates, similarity, inliers, use_homography)
    evidence = _evidence(index, tag, candidates, similarity, inliers, place_votes, use_homography)
    matches = [
        Match(r, index.tags[r], similarity.get(r, float(scores[r])), inliers.get(r) if use_homography else None)
        for r in candidates[: config.verify_top_n]
    ]
    return ViewResult(tag, place_scores, matches, evidence, use_homography, report, timings)


def _verified_rows(
    inliers: dict[int, int], similarity: dict[int, float], min_inliers: int, by_similarity: bool
) -> list[int]:
    """Images that pass the homography test, best first. When none does, the
    images with any inliers stand in as a guess: the answer then reads
    ``not_found`` but its candidate ranking is still the best available."""
    if by_similarity:
        ordered = sorted(inliers, key=lambda r: -similarity.get(r, 0.0))
    else:
        ordered = sorted(inliers, key=lambda r: (-inliers[r], -similarity.get(r, 0.0)))
    passed = [r for r in ordered if inliers[r] >= min_inliers]
    return passed or [r for r in ordered if inliers[r] > 0]


def _expansion_skipped(config: LocalizerConfig, why: str) -> dict:
    return {"mode": config.expansion, "seeds": 0, "added": 0, "rejected": 0, "skipped": why}


def _decide_place(
    index: MapIndex,
    graph: bool,
    place_votes: dict[str, float],
    candidates: list[int],
    similarity: dict[int, float],
    config: LocalizerConfig,
    adjacent: Adjacency | None,
    use_homography: bool,
    report: dict[str, dict],
) -> tuple[str | None, dict[str, float], list[int]]:
    """(the place, the votes, the candidates left): by the graph test when ``graph``, else
    the best verified image's tag, or without the homography test the top images' majority."""
    if graph and place_votes:
        place_votes, candidates = graph_test(index, place_votes, candidates, config, adjacent, report)
        tag = graph_answer(
            [index.tags[r] for r in candidates], place_votes, config.graph_winner if use_homography else "votes"
        )
        report["graph"]["winner"] = tag
    elif not candidates:
        tag = None
        if graph:
            report["graph"] = {"skipped": "no verified image to vote"}
    elif use_homography:
        tag = index.tags[candidates[0]]
    else:
        tag = majority_tag(index, candidates[: config.vote_top], similarity)
    return tag, place_votes, candidates


def _verify_ranked(verifier: Verifier, ranked: np.ndarray, config: LocalizerConfig, by_similarity: bool) -> bool:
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
    for row, row_tag in enumerate(index.tags):
        rows_of.setdefault(row_tag, []).append(row)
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
        verifier = Verifier(index, query, config.verify)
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
    fabmap_report: dict[str, Any] = {
        "probability": probability_of.get(tag, 0.0) if tag else 0.0,
        "new_place": new_place,
        "best": best,
    }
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
