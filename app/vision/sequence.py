"""Stage 5, the sequential-images test: the views of a short walk combined with a Viterbi
pass over the building graph, so that consecutive views sit at the same or adjacent places.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.vision import confidence
from app.vision.graph_test import Adjacency
from app.vision.localizer import ViewResult

__all__ = ["SequenceResult", "combine_sequence"]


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
    view_tags: list[str | None] = [tags[i] for i in path_from(start)]
    answer = tags[start]  # view_tags[0], as a str
    # Each path's total without the tie-break bonus.
    tag_scores = {tags[i]: float(sum(emission[k, t] for k, t in enumerate(path_from(i)))) for i in range(n_tags)}
    total = tag_scores[tags[start]]
    others = [float(best[i]) for i in range(n_tags) if i != start]
    second_total = max(others, default=0.0)
    n = len(views)
    current = views[0].evidence
    agreeing = sum(
        1 for v in views if v.tag is not None and (v.tag == answer or (adjacent and adjacent(v.tag, answer)))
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
    return SequenceResult(answer, view_tags, evidence, agreeing, {t: v for t, v in tag_scores.items() if v > 0})
