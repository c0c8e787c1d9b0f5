"""Self-calibration: the map's own images play queries, with themselves (and their walk
neighbours, or their whole walk) hidden, to fit the confidence models (``self_calibrate``)
and, from each walk hidden in turn (``probe_answers``), each place's look-alike inliers
(``look_alike_inliers``) and which places it was taken for (``probe_confusions``). ``stored_query`` and
``neighbourhood`` make such a self-query; the coverage report uses them too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np

from app.vision import confidence
from app.vision.graph_test import Adjacency
from app.vision.localizer import LocalizerConfig, localize_view
from app.vision.map_index import MapIndex
from app.vision.ranking import QueryFeatures
from app.vision.sequence import combine_sequence
from app.vision.verify import unpack_codes

__all__ = [
    "CALIBRATION_TESTS",
    "CalibrationSampling",
    "UNRECORDED_CALIBRATION_SAMPLING",
    "stored_query",
    "neighbourhood",
    "Sample",
    "self_calibrate",
    "calibration_samples",
    "walk_probes",
    "ProbeAnswer",
    "probe_answers",
    "look_alike_inliers",
    "probe_confusions",
    "fit_with_reliability",
    "reliability_features",
]


def stored_query(index: MapIndex, row: int) -> QueryFeatures:
    """A mapped image as a query (self-calibration): its stored words and descriptors."""
    words = index.words[row]
    return QueryFeatures(
        index.keypoints[row], words, unpack_codes(index.descriptors[row]), index.inverted.vectorize(words)
    )


def neighbourhood(index: MapIndex, row: int, frames: int | None) -> set[int]:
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
    confident wrong answers down; the floor does that now. On ie-tower-dev
    (docs/decisions/0029-calibration-sampling.md) a quarter unseen left the stride split's
    mid confidences too low (ECE 0.070-0.086 over three seeds); 15 % with twice the samples
    gave 0.042-0.049, with held-out walks still at most 2.1 % localized and wrong.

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


#: One self-localization answer: its evidence, the tag it named, and whether that was right.
Sample = tuple[confidence.Evidence, str, bool]


def self_calibrate(
    index: MapIndex,
    adjacent: Adjacency | None,
    config: LocalizerConfig = LocalizerConfig(),
    sampling: CalibrationSampling = CalibrationSampling(),
    progress: Callable[[float], None] | None = None,
) -> dict:
    """Fit the confidence models on the map itself.

    The map's images play queries as ``calibration_samples`` draws them. Returns
    ``{"verified": model, "unverified": model, "samples": n, "sampling": dict,
    "answered": {kind: n}, "right": {kind: n}}``; a model is left out when there is too
    little data (``confidence.fit``: fewer than ``MIN_FIT_SAMPLES`` answers, or all of them
    right or all wrong), and the default is used instead. A map with one image of each
    place has no right answer: the image asked is hidden, and its place with it.
    With two walks or more and ``sampling.walk_probes``, ``"look_alikes"`` is
    ``look_alike_inliers``'s answer and ``"probe_confusions"`` ``probe_confusions``', both
    from the same ``probe_answers``.
    """
    n = index.size
    if n < 4:
        # Too small to draw from: recorded as no answers, so the building says "map more
        # images", not that an older release made its index.
        nothing = {"verified": 0, "unverified": 0}
        return {"samples": 0, "sampling": sampling.to_dict(), "answered": dict(nothing), "right": dict(nothing)}
    probes = walk_probes(index, sampling.walk_probes)
    asked = min(sampling.samples, n)
    total_work = asked + sampling.sequences + sum(len(p) for _, p in probes)

    def done(units: int) -> None:
        if progress:
            progress(units / total_work)

    verified_samples, plain_samples = calibration_samples(index, adjacent, config, sampling, done)
    out: dict = {
        "samples": len(verified_samples) + len(plain_samples),
        "sampling": sampling.to_dict(),
        "answered": {"verified": len(verified_samples), "unverified": len(plain_samples)},
        "right": {
            "verified": int(sum(ok for _, _, ok in verified_samples)),
            "unverified": int(sum(ok for _, _, ok in plain_samples)),
        },
    }
    for kind, samples in (("verified", verified_samples), ("unverified", plain_samples)):
        model = fit_with_reliability(samples)
        if model:
            out[kind] = model
    if len(probes) >= 2:
        first = asked + sampling.sequences

        def tick(k: int) -> None:
            if k % 20 == 0:
                done(first + k)

        answers = probe_answers(index, adjacent, config, probes, tick)
        out["look_alikes"] = look_alike_inliers(index, answers)
        out["probe_confusions"] = probe_confusions(answers)
    return out


def calibration_samples(
    index: MapIndex,
    adjacent: Adjacency | None,
    config: LocalizerConfig = LocalizerConfig(),
    sampling: CalibrationSampling = CalibrationSampling(),
    done: Callable[[int], None] | None = None,
) -> tuple[list[Sample], list[Sample]]:
    """The answers the confidence models are fitted on: ``(verified, unverified)``.

    Mapped images play queries with themselves (and their walk neighbours within
    ``sampling.neighbour_frames``) hidden: a new photo of a mapped view. A share
    ``sampling.unseen_share`` of them has its whole walk hidden instead: a view the
    map may not contain, right only if another walk filmed the same place. Each is asked
    with the homography test (verified) and without it (unverified). Short walks of three
    such images, five frames apart, calibrate sequences (verified). For a map of 4 images
    or more; ``done(units)`` is told every 20 questions how many were asked.
    """
    rng = np.random.default_rng(sampling.seed)
    rows = rng.choice(index.size, size=min(sampling.samples, index.size), replace=False)
    verified_samples: list[Sample] = []
    plain_samples: list[Sample] = []
    for i, row in enumerate(rows):
        row = int(row)
        hidden = _hidden_for(index, [row], rng, index.walks[row] is not None, sampling)
        query = stored_query(index, row)
        truth = index.tags[row]
        for tests, samples in ((CALIBRATION_TESTS, verified_samples), (("graph",), plain_samples)):
            result = localize_view(index, query, tests, config, adjacent, hidden)
            if result.tag is not None:
                samples.append((result.evidence, result.tag, result.tag == truth))
        if done and i % 20 == 0:
            done(i)
    verified_samples += _sequence_samples(index, adjacent, config, sampling, rng, len(rows), done)
    return verified_samples, plain_samples


def _hidden_for(
    index: MapIndex, rows: list[int], rng: np.random.Generator, may_hide_walk: bool, sampling: CalibrationSampling
) -> set[int]:
    """The rows hidden while ``rows`` play queries: their whole walks for a share
    ``sampling.unseen_share`` of the draws (one draw of ``rng`` when ``may_hide_walk``), else
    their walk neighbours within ``sampling.neighbour_frames``."""
    hide_walk = may_hide_walk and rng.random() < sampling.unseen_share
    hidden: set[int] = set()
    for row in rows:
        hidden |= neighbourhood(index, row, None if hide_walk else sampling.neighbour_frames)
    return hidden


def _sequence_samples(
    index: MapIndex,
    adjacent: Adjacency | None,
    config: LocalizerConfig,
    sampling: CalibrationSampling,
    rng: np.random.Generator,
    before: int,
    done: Callable[[int], None] | None,
) -> list[Sample]:
    """``sampling.sequences`` answers of three views five frames apart along a walk of 11
    frames or more, combined by the sequence test. ``before``: the units done already."""
    by_walk: dict[str, list[tuple[int, int]]] = {}
    for r, (w, o) in enumerate(zip(index.walks, index.orders)):
        if w is not None and o is not None:
            by_walk.setdefault(w, []).append((o, r))
    order_lookup = {w: dict(items) for w, items in by_walk.items()}
    walks_with_room = [w for w, items in by_walk.items() if len(items) >= 11]
    samples: list[Sample] = []
    for j in range(sampling.sequences if walks_with_room else 0):
        walk = walks_with_room[int(rng.integers(len(walks_with_room)))]
        items = sorted(by_walk[walk])
        o, row = items[int(rng.integers(10, len(items)))]
        earlier = [order_lookup[walk].get(o - 5 * k) for k in (1, 2)]
        views = [row] + [v for v in earlier if v is not None]
        if len(views) < 3:
            continue
        hidden = _hidden_for(index, [int(v) for v in views], rng, True, sampling)
        results = [
            localize_view(index, stored_query(index, int(v)), CALIBRATION_TESTS, config, adjacent, hidden)
            for v in views
        ]
        combined = combine_sequence(results, adjacent)
        if combined.tag is not None:
            samples.append((combined.evidence, combined.tag, combined.tag == index.tags[row]))
        if done and j % 20 == 0:
            done(before + j)
    return samples


def walk_probes(index: MapIndex, per_walk: int) -> list[tuple[str, list[int]]]:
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


@dataclass(frozen=True, slots=True)
class ProbeAnswer:
    """One probe's answer while its whole walk was hidden: the place the frame shows, the
    place named (None when not found) and the best inliers of that answer."""

    tag: str
    named: str | None
    best_inliers: int

    @property
    def wrongly_named(self) -> str | None:
        """The place named when it is not the one the frame shows; None for a right answer or none."""
        return self.named if self.named != self.tag else None


def probe_answers(
    index: MapIndex,
    adjacent: Adjacency | None,
    config: LocalizerConfig,
    probes: list[tuple[str, list[int]]],
    tick: Callable[[int], None] | None = None,
) -> list[ProbeAnswer]:
    """Every probe of ``probes`` (``walk_probes``) asked of the map with its whole walk hidden
    (homography, query expansion and the graph test): a new walk's views, as a new user's
    photos are."""
    answers: list[ProbeAnswer] = []
    k = 0
    for _, rows in probes:
        hidden = neighbourhood(index, rows[0], None)  # the probe's whole walk
        for row in rows:
            result = localize_view(index, stored_query(index, row), CALIBRATION_TESTS, config, adjacent, hidden)
            answers.append(ProbeAnswer(index.tags[row], result.tag, int(result.evidence.best_inliers)))
            if tick:
                tick(k)
            k += 1
    return answers


def look_alike_inliers(index: MapIndex, answers: list[ProbeAnswer]) -> dict[str, list[int]]:
    """For each place of the map, the best inliers of every wrong answer among ``answers``
    (``probe_answers``: a probe's whole walk hidden) that named it, sorted; places never named
    wrongly get an empty list.

    A walk films places the rest of the map may not hold, and the identical wings of
    other floors then answer for them. On ie-tower-dev's held-out walks, most confident
    wrong answers named one such place (floor 9's hallway, for the hallways of other
    floors), which the sampled self-localization had found reliable.
    """
    found: dict[str, list[int]] = {tag: [] for tag in index.tags}
    for answer in answers:
        if (named := answer.wrongly_named) is not None:
            found[named].append(answer.best_inliers)
    return {tag: sorted(counts) for tag, counts in found.items()}


def probe_confusions(answers: list[ProbeAnswer]) -> dict[str, dict[str, int]]:
    """{place named: {place the probe showed: count}} over the wrong answers among
    ``answers``: which places a new walk's view of each place was taken for, read from the
    side of the answer (the places a photo naming it may show)."""
    out: dict[str, dict[str, int]] = {}
    for answer in answers:
        if (named := answer.wrongly_named) is not None:
            shown = out.setdefault(named, {})
            shown[answer.tag] = shown.get(answer.tag, 0) + 1
    return {named: dict(sorted(shown.items())) for named, shown in sorted(out.items())}


def fit_with_reliability(samples: list[Sample], prior_weight: float = 5.0) -> dict:
    """Fit the logistic model on ``reliability_features`` of ``samples``, with each place's
    reliability over all its samples recorded as ``"place_reliability"``."""
    if not samples:
        return {}
    rows, reliability = reliability_features(samples, prior_weight)
    model = confidence.fit(rows, np.array([ok for _, _, ok in samples]))
    if model:
        model["place_reliability"] = reliability
    return model


def reliability_features(samples: list[Sample], prior_weight: float = 5.0) -> tuple[np.ndarray, dict[str, float]]:
    """The (n, len(FEATURE_NAMES)) float64 feature rows of ``samples``, with each place's
    reliability as a feature, and each place's reliability over all its samples.

    A place's reliability is its answers' success rate, shrunk toward the overall
    rate by ``prior_weight`` pseudo-answers; each sample sees it computed without
    itself (leave one out), so the feature cannot simply echo the label.
    """
    overall = float(np.mean([ok for _, _, ok in samples]))
    right: dict[str, int] = {}
    seen: dict[str, int] = {}
    for _, tag, ok in samples:
        seen[tag] = seen.get(tag, 0) + 1
        right[tag] = right.get(tag, 0) + int(ok)
    rows = []
    for evidence, tag, ok in samples:
        loo = (right[tag] - int(ok) + prior_weight * overall) / (seen[tag] - 1 + prior_weight)
        rows.append(confidence.feature_vector(replace(evidence, place_reliability=loo)))
    reliability = {tag: round((right[tag] + prior_weight * overall) / (seen[tag] + prior_weight), 4) for tag in seen}
    return np.array(rows), reliability
