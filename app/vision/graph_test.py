"""Stage 4, the physical-graph test: a vote over place tags weighted by inliers and
similarity (adjacent places may support each other: ``neighbour_support``); minority tags
are rejected. ``graph_answer`` then names the place: the best verified image among the kept
tags (``graph_winner="best_image"``, the default) or the vote winner (``"votes"``, the thesis).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from app.vision.map_index import MapIndex

if TYPE_CHECKING:
    from app.vision.localizer import LocalizerConfig

__all__ = ["Adjacency", "weighted_votes", "graph_test", "graph_answer"]

#: Whether two place tags are adjacent in the building graph.
Adjacency = Callable[[str, str], bool]


def weighted_votes(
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


def graph_test(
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
    winner = max(supported, key=supported.__getitem__)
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
    image that verifies best (stride split, docs/decisions/0028-graph-test-best-image.md)."""
    if winner == "best_image" and kept_tags_best_first:
        return kept_tags_best_first[0]
    return max(votes, key=votes.__getitem__)
