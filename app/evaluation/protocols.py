"""Evaluation protocols: which manifest rows make the map and which are asked as questions.

Every protocol returns a ``Split``: the ``gallery`` rows to map, and ``questions``, each a
``Question`` whose ``rows[0]`` is the current frame and ``rows[1:]`` the earlier frames of its
walk, most recent first (the order the localize endpoint expects). No question row is ever a
gallery row; each protocol checks that and raises ``ValueError`` otherwise.

- ``stride_split``: the manifest's own split. Gallery = ``split == "gallery"``; one question per
  ``split == "query"`` row. With ``sequence=N`` a question also carries the N-1 previous *query*
  frames of the same walk (ordered by ``frame``), so no sequence photo is in the map. The first
  query frames of a walk have fewer earlier query frames: they are asked with as many as exist,
  and ``Split.details["short_sequences"]`` counts them.
- ``heldout_walk_split``: for every tag filmed in more than one walk, its longest walk (most
  frames of that tag; ties go to the lexicographically smallest walk id) is held out, and every
  frame of it, gallery or query, is a question. The gallery is every other row. Sequences use the
  N-1 previous held-out frames of the same walk; short ones are counted as above.
- ``retrieval_split``: gallery = ``split == "gallery"``, one single-frame question per
  ``split == "query"`` row, correct when the predicted tag is in the row's ``matches`` (or is
  its tag when ``matches`` is empty). This is the protocol for image-level Recall@K.

Rows whose ``split`` is neither ``gallery`` nor ``query`` are left out of the stride and
retrieval protocols and counted in ``details["ignored"]``.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.evaluation.manifest import ManifestRow

__all__ = [
    "Question",
    "Split",
    "stride_split",
    "held_out_walks",
    "heldout_walk_split",
    "retrieval_split",
    "PROTOCOLS",
]

GALLERY = "gallery"
QUERY = "query"


@dataclass(frozen=True)
class Question:
    """One question: ``rows[0]`` is the current frame, ``rows[1:]`` the earlier ones, most
    recent first. The answer is judged against ``rows[0]``."""

    rows: list[ManifestRow]

    def __post_init__(self) -> None:
        if not self.rows:
            raise ValueError("a question needs at least one row")

    @property
    def current(self) -> ManifestRow:
        return self.rows[0]

    @property
    def tag(self) -> str:
        """The place the current frame shows."""
        return self.rows[0].tag

    @property
    def accepted(self) -> frozenset[str]:
        """Tags that count as correct: the current row's ``matches``, else its tag."""
        return self.rows[0].accepted

    @property
    def paths(self) -> list[Path]:
        """Image files in upload order (current first)."""
        return [row.path for row in self.rows]


@dataclass(frozen=True)
class Split:
    """The rows to map and the questions to ask. ``details`` records how the split was made:
    ``protocol``, ``sequence``, ``short_sequences`` (questions with fewer than ``sequence``
    frames), ``lengths`` (frames per question -> questions), ``ignored`` (rows used by neither side) and, for held-out walks, ``held_out``
    (tag -> walk id)."""

    gallery: list[ManifestRow]
    questions: list[Question]
    details: dict[str, Any] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        """``{"gallery": ..., "questions": ..., "short_sequences": ...}``."""
        return {
            "gallery": len(self.gallery),
            "questions": len(self.questions),
            "short_sequences": int(self.details.get("short_sequences", 0)),
        }


def _check_sequence(sequence: int) -> None:
    if not isinstance(sequence, int) or sequence < 1:
        raise ValueError(f"sequence must be an integer >= 1, got {sequence!r}")


def _sequences(rows: Sequence[ManifestRow], sequence: int) -> list[Question]:
    """Questions for ``rows`` (manifest order kept), each with up to ``sequence - 1`` earlier
    rows of the same walk from ``rows``."""
    if sequence == 1:
        return [Question([row]) for row in rows]
    by_walk: dict[str, list[ManifestRow]] = defaultdict(list)
    for row in rows:
        if row.walk is None or row.frame is None:
            raise ValueError(
                f"line {row.line}: sequences need 'walk' and 'frame' for every question row ({row.path.name})"
            )
        by_walk[row.walk].append(row)
    earlier: dict[int, list[ManifestRow]] = {}
    for walk_rows in by_walk.values():
        ordered = sorted(walk_rows, key=lambda r: (r.frame, r.line))
        for i, row in enumerate(ordered):
            earlier[id(row)] = ordered[max(0, i - sequence + 1) : i][::-1]
    return [Question([row, *earlier[id(row)]]) for row in rows]


def _sequence_details(questions: Sequence[Question], sequence: int) -> dict[str, Any]:
    lengths = Counter(len(q.rows) for q in questions)
    return {
        "sequence": sequence,
        "short_sequences": sum(n for length, n in lengths.items() if length < sequence),
        "lengths": dict(sorted(lengths.items())),
    }


def _disjoint(gallery: Iterable[ManifestRow], questions: Iterable[Question]) -> None:
    mapped = {row.path for row in gallery}
    for question in questions:
        for row in question.rows:
            if row.path in mapped:
                raise ValueError(f"line {row.line}: question image {row.path} is also in the gallery")


def stride_split(rows: Sequence[ManifestRow], sequence: int = 1) -> Split:
    """The manifest's own gallery/query split; see the module docstring.

    ``sequence > 1`` needs ``walk`` and ``frame`` on every query row (``ValueError`` otherwise).
    """
    _check_sequence(sequence)
    gallery = [row for row in rows if row.split == GALLERY]
    queries = [row for row in rows if row.split == QUERY]
    questions = _sequences(queries, sequence)
    _disjoint(gallery, questions)
    details = {
        "protocol": "stride",
        **_sequence_details(questions, sequence),
        "ignored": len(rows) - len(gallery) - len(queries),
    }
    return Split(gallery, questions, details)


def held_out_walks(rows: Sequence[ManifestRow]) -> dict[str, str]:
    """For every tag seen in more than one walk: the walk to hold out (most frames of the tag,
    ties to the smallest walk id). Rows without a walk do not count as a walk."""
    frames: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for row in rows:
        if row.walk is not None:
            frames[row.tag][row.walk] += 1
    return {
        tag: min(walks, key=lambda walk: (-walks[walk], walk))
        for tag, walks in sorted(frames.items())
        if len(walks) > 1
    }


def heldout_walk_split(rows: Sequence[ManifestRow], sequence: int = 1) -> Split:
    """Hold out each multi-walk tag's longest walk as questions; map with everything else.

    Questions are in manifest order. A question's earlier frames are the previous held-out frames
    of the same walk (by ``frame``), so they are never in the gallery either.
    """
    _check_sequence(sequence)
    held_out = held_out_walks(rows)
    chosen = set(held_out.items())
    asked = [row for row in rows if (row.tag, row.walk) in chosen]
    gallery = [row for row in rows if (row.tag, row.walk) not in chosen]
    questions = _sequences(asked, sequence)
    _disjoint(gallery, questions)
    details = {
        "protocol": "heldout-walk",
        **_sequence_details(questions, sequence),
        "ignored": 0,
        "held_out": held_out,
    }
    return Split(gallery, questions, details)


def retrieval_split(rows: Sequence[ManifestRow], sequence: int = 1) -> Split:
    """Gallery = ``split == "gallery"``; one single-frame question per query row, judged against
    its ``matches``. See the module docstring. ``sequence`` exists so that every protocol has
    one signature; anything but 1 raises ``ValueError``."""
    if sequence != 1:
        raise ValueError("the retrieval protocol asks single images; use sequence=1")
    split = stride_split(rows, sequence=1)
    split.details["protocol"] = "retrieval"
    return split


PROTOCOLS = {
    "stride": stride_split,
    "heldout-walk": heldout_walk_split,
    "retrieval": retrieval_split,
}
"""Protocol name (as on the ``wayfinder eval --protocol`` flag) -> ``f(rows, sequence=1)``."""
