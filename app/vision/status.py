"""The status rule: an answer's evidence -> ``localized``, ``uncertain`` or ``not_found``
and a calibrated confidence (``decide``; ``fabmap_decide`` for the FAB-MAP scorer).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from app.vision import confidence

__all__ = ["StatusConfig", "LEGACY_LOCALIZED_MIN_INLIERS", "decide", "localized_floor", "status_for", "fabmap_decide"]


@dataclass(frozen=True)
class StatusConfig:
    """The status rule's thresholds (chosen on ie-tower-dev; docs/decisions/0026, 0027).

    - ``localized_confidence`` / ``not_found_confidence``: ``decide``'s ``localized_at`` and
      ``not_found_below``;
    - ``localized_min_inliers``: a verified answer is ``localized`` only with this many inliers
      or more (a sequence: their mean over the views), whatever the confidence; 0 turns it
      off. A place's own floor can be higher: its look-alikes' inliers at
      ``look_alike_percentile`` (``localized_floor``). A place the look-alike probes did not
      cover (an index trained before them, a map of one walk, a place added incrementally)
      needs at least ``unprobed_min_inliers``, the single floor chosen before the probes;
    - ``unverified_localized_confidence``: without the homography test there are no inliers
      to floor, so such an answer needs this confidence instead of ``localized_confidence``;
    - ``fabmap_threshold``: with the FAB-MAP scorer, the posterior a place needs to be
      reported (the FAB-MAP paper's 0.9).
    """

    localized_confidence: float = 0.5
    not_found_confidence: float = 0.2
    localized_min_inliers: int = 22
    look_alike_percentile: float = 75.0
    unprobed_min_inliers: int = 34
    unverified_localized_confidence: float = 0.8
    fabmap_threshold: float = 0.9

    def __post_init__(self) -> None:
        for name in ("localized_confidence", "not_found_confidence", "unverified_localized_confidence"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be between 0 and 1, not {getattr(self, name)!r}")
        if not 0.0 < self.fabmap_threshold <= 1.0:
            raise ValueError(f"fabmap_threshold must be over 0 and at most 1, not {self.fabmap_threshold!r}")
        if not 0.0 <= self.look_alike_percentile <= 100.0:
            raise ValueError(f"look_alike_percentile must be between 0 and 100, not {self.look_alike_percentile!r}")
        if self.localized_min_inliers < 0 or self.unprobed_min_inliers < 0:
            raise ValueError("localized_min_inliers and unprobed_min_inliers must be at least 0")
        if self.not_found_confidence > self.localized_confidence:
            raise ValueError("not_found_confidence must not exceed localized_confidence")

    def to_dict(self) -> dict:
        return asdict(self)


#: The inlier floor of every place before floors were set per place from look-alikes
#: (chosen on ie-tower-dev; docs/decisions/0026-status-thresholds.md): the default floor of a place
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


def fabmap_decide(probability: float, has_tag: bool, threshold: float) -> tuple[str, float]:
    """FAB-MAP's own rule: ``localized`` when the place's posterior reaches
    ``threshold`` (the paper's 0.9), else ``not_found``; the posterior is the confidence."""
    if not has_tag:
        return "not_found", 0.0
    return ("localized" if probability >= threshold else "not_found"), float(probability)
