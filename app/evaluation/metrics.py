"""Evaluation metrics over plain answer records.

An ``Answer`` is what the localizer said about one question, plus the truth to judge it by. The
definitions used throughout:

- **correct**: ``predicted_tag`` is in ``accepted`` (``None`` is never correct). This is what
  ``confidence`` claims the probability of, so calibration, precision and the PR curve use it.
- **top places**: ``predicted_tag`` (when given) followed by ``ranked_tags``, with repeats and
  ``None`` removed, order kept. Several images of one place fill one slot only, so top-5 means
  five *distinct* places. Place top-K asks whether any of the first K is accepted; for an answer
  with no ``predicted_tag`` (``not_found``) the ranking still counts, as a ranking metric should.
- **Recall@K** (image level, VPR style): any of the first K entries of ``ranked_image_tags``
  (one tag per retrieved image, duplicates kept) is accepted.
- **distractor**: a question from outside the map, ``accepted`` empty. The right answer is
  ``not_found`` or ``uncertain``. ``summarize`` reports them apart (``distractor_summary``) and
  computes the in-map metrics without them.

Functions return ``None`` where a figure does not apply (no questions, no localized answers).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, cast

import numpy as np

__all__ = [
    "STATUSES",
    "Answer",
    "PRCurve",
    "distinct",
    "place_top_k",
    "floor_top1",
    "recall_at_k",
    "status_shares",
    "precision_when_localized",
    "share_localized",
    "wrong_localized_share",
    "pr_curve",
    "pr_auc",
    "reliability",
    "expected_calibration_error",
    "precision_above",
    "top_confusions",
    "latency_percentiles",
    "distractor_summary",
    "summarize",
    "detection_delay",
    "off_route_figures",
    "bootstrap_intervals",
    "INTERVAL_FIGURES",
    "METRIC_KEYS",
]

STATUSES = ("localized", "uncertain", "not_found")

METRIC_KEYS = (
    "place_top1",
    "place_top5",
    "floor_top1",
    "recall_at_1",
    "recall_at_5",
    "recall_at_10",
    "precision_when_localized",
    "share_localized",
    "wrong_localized_share",
    "pr_auc",
    "ece",
    "latency_ms_p50",
    "latency_ms_p95",
)
"""The keys ``summarize(...)["metrics"]`` may hold, in display order."""


def distinct(items: Iterable[str | None]) -> list[str]:
    """``items`` without ``None`` and without repeats, first occurrence kept."""
    seen: set[str] = set()
    out: list[str] = []
    for item in items:
        if item is not None and item not in seen:
            seen.add(item)
            out.append(item)
    return out


@dataclass(frozen=True)
class Answer:
    """One question's answer and its truth.

    - ``question_tag``: the place the current frame shows (a label for distractors);
    - ``accepted``: tags that count as correct; empty for a distractor;
    - ``status``: one of ``STATUSES``; ``predicted_tag``: ``None`` when not found;
    - ``confidence``: in [0, 1], the claimed probability that ``predicted_tag`` is right;
    - ``ranked_tags``: candidate places in rank order (duplicates allowed, dropped by
      ``top_places``); ``ranked_image_tags``: the tag of each retrieved image, in rank order;
    - ``true_floor`` / ``predicted_floor``: the question's floor and the floor of the top place
      (``with_floors`` fills them from a tag -> floor map);
    - ``latency_ms``: milliseconds per stage; a ``"total"`` entry, when present, is the total,
      otherwise the stages are summed.

    Lists are stored as tuples and ``accepted`` as a frozenset.
    """

    question_tag: str
    accepted: frozenset[str]
    status: str
    predicted_tag: str | None
    confidence: float
    ranked_tags: tuple[str, ...] = ()
    ranked_image_tags: tuple[str, ...] = ()
    true_floor: int | None = None
    predicted_floor: int | None = None
    latency_ms: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")
        confidence = float(self.confidence)
        if not math.isfinite(confidence) or not 0.0 <= confidence <= 1.0:
            raise ValueError(f"confidence must be in [0, 1], got {self.confidence!r}")
        object.__setattr__(self, "confidence", confidence)
        object.__setattr__(self, "accepted", frozenset(self.accepted))
        object.__setattr__(self, "ranked_tags", tuple(self.ranked_tags))
        object.__setattr__(self, "ranked_image_tags", tuple(self.ranked_image_tags))
        object.__setattr__(self, "latency_ms", {k: float(v) for k, v in dict(self.latency_ms).items()})

    @property
    def is_distractor(self) -> bool:
        """True for a question from outside the map (nothing is accepted)."""
        return not self.accepted

    @property
    def correct(self) -> bool:
        """The predicted tag is accepted."""
        return self.predicted_tag is not None and self.predicted_tag in self.accepted

    def top_places(self) -> list[str]:
        """Distinct places in rank order: the predicted tag first, then ``ranked_tags``."""
        return distinct([self.predicted_tag, *self.ranked_tags])

    @property
    def top_place(self) -> str | None:
        places = self.top_places()
        return places[0] if places else None

    @property
    def total_latency_ms(self) -> float | None:
        if not self.latency_ms:
            return None
        if "total" in self.latency_ms:
            return self.latency_ms["total"]
        return float(sum(self.latency_ms.values()))

    def with_floors(self, floor_of: Mapping[str, int]) -> Answer:
        """A copy whose missing floors are looked up in ``floor_of`` (tag -> floor): the true
        floor from ``question_tag``, the predicted one from ``top_place``."""
        true_floor = self.true_floor if self.true_floor is not None else floor_of.get(self.question_tag)
        top = self.top_place
        predicted = self.predicted_floor
        if predicted is None and top is not None:
            predicted = floor_of.get(top)
        return replace(self, true_floor=true_floor, predicted_floor=predicted)


def _mean(flags: Sequence[bool]) -> float | None:
    return float(sum(flags)) / len(flags) if flags else None


def place_top_k(answers: Sequence[Answer], k: int) -> float | None:
    """Share of answers with an accepted tag among their first ``k`` distinct places."""
    return _mean([any(t in a.accepted for t in a.top_places()[:k]) for a in answers])


def floor_top1(answers: Sequence[Answer]) -> float | None:
    """Share of answers (among those with a ``true_floor``) whose top place is on the right
    floor; a missing ``predicted_floor`` is wrong. ``None`` when no answer has a floor."""
    with_floor = [a for a in answers if a.true_floor is not None]
    return _mean([a.predicted_floor == a.true_floor for a in with_floor])


def recall_at_k(answers: Sequence[Answer], k: int) -> float | None:
    """Image-level Recall@K: share of answers with an accepted tag among their first ``k``
    retrieved images (``ranked_image_tags[:k]``)."""
    return _mean([any(t in a.accepted for t in a.ranked_image_tags[:k]) for a in answers])


def status_shares(answers: Sequence[Answer]) -> dict[str, float]:
    """``{status: share of answers}`` for every status (zeros when there are no answers)."""
    counts = Counter(a.status for a in answers)
    n = len(answers)
    return {s: (counts[s] / n if n else 0.0) for s in STATUSES}


def precision_when_localized(answers: Sequence[Answer]) -> float | None:
    """Among ``localized`` answers, the share that are correct; ``None`` if none localized."""
    return _mean([a.correct for a in answers if a.status == "localized"])


def share_localized(answers: Sequence[Answer]) -> float | None:
    """Share of all answers that are ``localized``."""
    return _mean([a.status == "localized" for a in answers])


def wrong_localized_share(answers: Sequence[Answer]) -> float | None:
    """Share of all answers that are ``localized`` and wrong: the dangerous ones."""
    return _mean([a.status == "localized" and not a.correct for a in answers])


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall when answers with ``confidence >= threshold`` are accepted.

    Arrays of shape (m,), one point per distinct confidence, thresholds descending, so recall
    never decreases along the arrays. ``n_questions`` is the recall denominator."""

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    n_questions: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "thresholds": [float(v) for v in self.thresholds],
            "precision": [float(v) for v in self.precision],
            "recall": [float(v) for v in self.recall],
            "n_questions": self.n_questions,
        }


def pr_curve(answers: Sequence[Answer]) -> PRCurve:
    """Sweep a threshold ``t`` over the confidences of the answers that name a place.

    At ``t`` an answer is *accepted* when it has a ``predicted_tag`` and ``confidence >= t``
    (whatever its status: the sweep stands in for the status thresholds).
    precision(t) = correct accepted / accepted; recall(t) = correct accepted / all questions
    (answers without a prediction included), so recall can end below 1.
    """
    named = [a for a in answers if a.predicted_tag is not None]
    if not named:
        empty = np.zeros(0, np.float64)
        return PRCurve(empty, empty.copy(), empty.copy(), len(answers))
    confidence = np.array([a.confidence for a in named], np.float64)
    correct = np.array([a.correct for a in named], np.float64)
    order = np.argsort(-confidence, kind="stable")
    confidence, correct = confidence[order], correct[order]
    hits = np.cumsum(correct)
    taken = np.arange(1, len(named) + 1, dtype=np.float64)
    # Keep the last index of each run of equal confidences: ties are accepted together.
    last = np.r_[np.nonzero(np.diff(confidence))[0], len(named) - 1]
    return PRCurve(
        thresholds=confidence[last],
        precision=hits[last] / taken[last],
        recall=hits[last] / len(answers),
        n_questions=len(answers),
    )


def pr_auc(answers_or_curve: Sequence[Answer] | PRCurve) -> float | None:
    """Area under the PR curve as average precision: sum of (r_i - r_{i-1}) * p_i with
    r_0 = 0 (a step function, no optimistic interpolation). At most the final recall, since
    recall counts every question. ``None`` without questions."""
    curve = answers_or_curve if isinstance(answers_or_curve, PRCurve) else pr_curve(answers_or_curve)
    if curve.n_questions == 0:
        return None
    if len(curve.recall) == 0:
        return 0.0
    steps = np.diff(np.r_[0.0, curve.recall])
    return float(np.sum(steps * curve.precision))


def reliability(answers: Sequence[Answer], bins: int = 10) -> list[dict[str, Any]]:
    """Reliability diagram data over all answers: ``bins`` equal-width confidence bins on
    [0, 1] (the last one closed), each ``{lower, upper, count, mean_confidence, accuracy}``;
    ``accuracy`` is the share correct. Empty bins have ``None`` means."""
    if bins < 1:
        raise ValueError("bins must be >= 1")
    confidence = np.array([a.confidence for a in answers], np.float64)
    correct = np.array([a.correct for a in answers], np.float64)
    # Against the edges the bins report, not confidence * bins: 0.29 * 100 is 28.999...,
    # which put an answer at exactly 0.29 in the bin below.
    edges = np.arange(bins + 1) / bins
    index = np.minimum(np.searchsorted(edges, confidence, side="right") - 1, bins - 1)
    out: list[dict[str, Any]] = []
    for b in range(bins):
        mask = index == b
        count = int(mask.sum())
        out.append(
            {
                "lower": b / bins,
                "upper": (b + 1) / bins,
                "count": count,
                "mean_confidence": float(confidence[mask].mean()) if count else None,
                "accuracy": float(correct[mask].mean()) if count else None,
            }
        )
    return out


def expected_calibration_error(
    answers_or_bins: Sequence[Answer] | Sequence[dict[str, Any]], bins: int = 10
) -> float | None:
    """ECE = sum over bins of count/N * |accuracy - mean confidence|. Accepts answers (binned
    with ``bins``) or the output of ``reliability``. ``None`` without answers."""
    # The first item tells which of the two the whole sequence is; an empty one is an empty table.
    table: Sequence[dict[str, Any]]
    if answers_or_bins and isinstance(answers_or_bins[0], Answer):
        table = reliability(cast(Sequence[Answer], answers_or_bins), bins)
    else:
        table = cast(Sequence[dict[str, Any]], answers_or_bins)
    total = sum(int(b["count"]) for b in table)
    if total == 0:
        return None
    return float(sum(b["count"] / total * abs(b["accuracy"] - b["mean_confidence"]) for b in table if b["count"]))


def precision_above(answers: Sequence[Answer], threshold: float = 0.9) -> dict[str, Any]:
    """Among answers with ``confidence >= threshold``: ``{threshold, count, share, precision}``
    (share of all answers; precision ``None`` when none qualify)."""
    confident = [a for a in answers if a.confidence >= threshold]
    return {
        "threshold": float(threshold),
        "count": len(confident),
        "share": len(confident) / len(answers) if answers else None,
        "precision": _mean([a.correct for a in confident]),
    }


def top_confusions(answers: Sequence[Answer], n: int = 10) -> list[dict[str, Any]]:
    """The ``n`` most frequent ``(true, predicted)`` place pairs among wrong answers, where
    ``predicted`` is the answer's top place (answers with no place at all are skipped) and a
    top place is wrong when not accepted. Each item ``{true, predicted, count}``, most
    frequent first, ties by tag."""
    pairs = Counter(
        (a.question_tag, a.top_place) for a in answers if a.top_place is not None and a.top_place not in a.accepted
    )
    ranked = sorted(pairs.items(), key=lambda item: (-item[1], item[0]))
    return [{"true": t, "predicted": p, "count": c} for (t, p), c in ranked[:n]]


def latency_percentiles(answers: Sequence[Answer]) -> dict[str, dict[str, float]]:
    """``{stage: {"p50", "p95"}}`` in milliseconds, over the answers that timed that stage,
    plus ``"total"`` (see ``Answer.total_latency_ms``). Empty when nothing was timed."""
    samples: dict[str, list[float]] = {}
    for a in answers:
        for stage, ms in a.latency_ms.items():
            if stage != "total":
                samples.setdefault(stage, []).append(ms)
    totals = [t for t in (a.total_latency_ms for a in answers) if t is not None]
    if totals:
        samples["total"] = totals
    return {
        stage: {
            "p50": float(np.percentile(values, 50)),
            "p95": float(np.percentile(values, 95)),
        }
        for stage, values in samples.items()
    }


def distractor_summary(answers: Sequence[Answer]) -> dict[str, Any] | None:
    """Over the distractors among ``answers`` (empty ``accepted``): ``{count, share_not_found,
    share_uncertain, share_localized}``; a localized distractor is always wrong. ``None`` when
    there are none."""
    outside = [a for a in answers if a.is_distractor]
    if not outside:
        return None
    shares = status_shares(outside)
    return {
        "count": len(outside),
        "share_not_found": shares["not_found"],
        "share_uncertain": shares["uncertain"],
        "share_localized": shares["localized"],
    }


def summarize(answers: Sequence[Answer], *, bins: int = 10, confident: float = 0.9) -> dict[str, Any]:
    """Every figure of a run, JSON-ready.

    Returns ``{"metrics", "status_shares", "calibration", "pr_curve", "confusions",
    "latency_ms", "counts", "distractors"}``. ``metrics`` holds the ``METRIC_KEYS`` that apply,
    computed over the in-map questions (``floor_top1`` only when floors are known, Recall@K
    only when image rankings are given, latency over every answer when timed; a figure that is
    ``None`` is left out). ``calibration`` is ``{"bins", "ece", "confident"}`` where
    ``confident`` is ``precision_above(..., confident)``. ``distractors`` is
    ``distractor_summary`` (``None`` without distractors).
    """
    in_map = [a for a in answers if not a.is_distractor]
    curve = pr_curve(in_map)
    table = reliability(in_map, bins)
    ece = expected_calibration_error(table)
    values: dict[str, float | None] = {}
    if in_map:
        values["place_top1"] = place_top_k(in_map, 1)
        values["place_top5"] = place_top_k(in_map, 5)
        if any(a.true_floor is not None for a in in_map):
            values["floor_top1"] = floor_top1(in_map)
        if any(a.ranked_image_tags for a in in_map):
            for k in (1, 5, 10):
                values[f"recall_at_{k}"] = recall_at_k(in_map, k)
        values["precision_when_localized"] = precision_when_localized(in_map)
        values["share_localized"] = share_localized(in_map)
        values["wrong_localized_share"] = wrong_localized_share(in_map)
        values["pr_auc"] = pr_auc(curve)
        values["ece"] = ece
    latency = latency_percentiles(answers)
    if "total" in latency:
        values["latency_ms_p50"] = latency["total"]["p50"]
        values["latency_ms_p95"] = latency["total"]["p95"]
    metrics = {key: float(value) for key in METRIC_KEYS if (value := values.get(key)) is not None}
    return {
        "metrics": metrics,
        "status_shares": status_shares(in_map),
        "calibration": {"bins": table, "ece": ece, "confident": precision_above(in_map, confident)},
        "pr_curve": curve.to_dict(),
        "confusions": top_confusions(in_map),
        "latency_ms": latency,
        "counts": {"questions": len(in_map), "distractors": len(answers) - len(in_map)},
        "distractors": distractor_summary(answers),
    }


def detection_delay(left: Sequence[bool], flagged: Sequence[bool]) -> int | None:
    """How many observations it took to notice leaving the route: counted from the first
    observation off the route (``left``), that one included (1: noticed at once), to the
    first one ``flagged`` off route from then on. ``None`` when it never left or was never
    flagged after leaving."""
    if len(left) != len(flagged):
        raise ValueError("left and flagged need one flag per observation")
    start = next((i for i, off in enumerate(left) if off), None)
    if start is None:
        return None
    return next((i - start + 1 for i in range(start, len(flagged)) if flagged[i]), None)


def off_route_figures(journeys: Sequence[tuple[Sequence[bool], Sequence[bool]]], within: int = 2) -> dict[str, Any]:
    """Over journeys given as (``left``, ``flagged``) flags per observation (see
    ``detection_delay``): ``{off_route_journeys, noticed_within, share_noticed_within,
    share_never_noticed, delays, on_route_observations, false_alarms, false_alarm_share}``.
    ``delays`` maps a delay (``"never"`` for ``None``) to its journeys; a false alarm is an
    observation flagged off route while still on it. Shares are ``None`` without journeys
    that left (or observations on route)."""
    delays: list[int | None] = []
    on_route = alarms = 0
    for left, flagged in journeys:
        if any(left):
            delays.append(detection_delay(left, flagged))
        for off, flag in zip(left, flagged, strict=True):
            if not off:
                on_route += 1
                alarms += bool(flag)
    counted = Counter("never" if d is None else d for d in delays)
    return {
        "off_route_journeys": len(delays),
        "noticed_within": within,
        "share_noticed_within": _mean([d is not None and d <= within for d in delays]),
        "share_never_noticed": _mean([d is None for d in delays]),
        "delays": {str(k): counted[k] for k in sorted(counted, key=lambda k: (k == "never", str(k).zfill(6)))},
        "on_route_observations": on_route,
        "false_alarms": alarms,
        "false_alarm_share": alarms / on_route if on_route else None,
    }


#: The figures ``bootstrap_intervals`` gives an interval for by default.
INTERVAL_FIGURES: dict[str, Callable[[Sequence[Answer]], float | None]] = {
    "place_top1": lambda answers: place_top_k(answers, 1),
    "share_localized": share_localized,
    "wrong_localized_share": wrong_localized_share,
    "ece": expected_calibration_error,
    "precision_at_90": lambda answers: precision_above(answers, 0.9)["precision"],
}


def bootstrap_intervals(
    groups: Sequence[Sequence[Answer]],
    figures: Mapping[str, Callable[[Sequence[Answer]], float | None]] = INTERVAL_FIGURES,
    rounds: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, list[float] | None]:
    """``{figure: [low, high]}``: the central ``level`` share of each figure's values over
    ``rounds`` draws of ``len(groups)`` groups with replacement, their answers pooled (the
    percentile bootstrap over groups: one journey's answers hang together, so whole journeys
    are drawn). ``None`` for a figure no draw defines; ``{}`` without groups."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be between 0 and 1, got {level}")
    if not groups:
        return {}
    rng = np.random.default_rng(seed)
    values: dict[str, list[float]] = {name: [] for name in figures}
    for _ in range(rounds):
        drawn = [answer for k in rng.integers(len(groups), size=len(groups)) for answer in groups[k]]
        for name, figure in figures.items():
            value = figure(drawn)
            if value is not None:
                values[name].append(float(value))
    tail = 100.0 * (1.0 - level) / 2.0
    return {
        name: [float(np.percentile(v, tail)), float(np.percentile(v, 100.0 - tail))] if v else None
        for name, v in values.items()
    }
