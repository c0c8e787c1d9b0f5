"""Split protocols on a small synthetic manifest, and on the shared datasets when present."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.evaluation.manifest import ManifestRow, read_manifest
from app.evaluation.protocols import (
    PROTOCOLS,
    held_out_walks,
    heldout_walk_split,
    retrieval_split,
    stride_split,
)

DATASETS = Path(__file__).resolve().parents[2].parent / "shared" / "datasets"

# (tag, walk, frame, split). Rows are deliberately not in frame order.
SCENE = [
    ("A", "a1", 6, "query"),
    ("A", "a1", 1, "gallery"),
    ("A", "a1", 3, "query"),
    ("A", "a1", 2, "gallery"),
    ("A", "a1", 5, "query"),
    ("A", "a1", 4, "gallery"),
    ("A", "a1", 8, "query"),
    ("A", "a2", 1, "gallery"),
    ("A", "a2", 2, "query"),
    ("A", "a2", 3, "gallery"),
    ("B", "b9", 1, "gallery"),
    ("B", "b9", 2, "query"),
    ("B", "b10", 1, "gallery"),
    ("B", "b10", 2, "query"),
    ("C", "c1", 1, "gallery"),
    ("C", "c1", 2, "query"),
    ("C", "c1", 3, "gallery"),
    ("C", "c1", 4, "gallery"),
]


@pytest.fixture
def rows(tmp_path: Path) -> list[ManifestRow]:
    lines = ["path,tag,walk,frame,split"]
    lines += [f"img/{walk}_{frame}.jpg,{tag},{walk},{frame},{split}" for tag, walk, frame, split in SCENE]
    manifest = tmp_path / "manifest.csv"
    manifest.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return read_manifest(manifest)


def ids(rows: list[ManifestRow]) -> list[tuple[str | None, int | None]]:
    return [(row.walk, row.frame) for row in rows]


def assert_no_gallery_photo(split) -> None:
    gallery = {row.path for row in split.gallery}
    for question in split.questions:
        assert not gallery & set(question.paths)


def test_stride_single(rows: list[ManifestRow]) -> None:
    split = stride_split(rows)
    assert len(split.gallery) == 10 and all(r.split == "gallery" for r in split.gallery)
    assert len(split.questions) == 8 and all(len(q.rows) == 1 for q in split.questions)
    assert split.counts() == {"gallery": 10, "questions": 8, "short_sequences": 0}
    assert_no_gallery_photo(split)


def test_stride_sequences_use_earlier_query_frames_only(rows: list[ManifestRow]) -> None:
    split = stride_split(rows, sequence=3)
    by_current = {(q.current.walk, q.current.frame): ids(q.rows) for q in split.questions}
    # Most recent first, query frames of the same walk only (frames 1, 2, 4 are gallery).
    assert by_current[("a1", 8)] == [("a1", 8), ("a1", 6), ("a1", 5)]
    assert by_current[("a1", 6)] == [("a1", 6), ("a1", 5), ("a1", 3)]
    assert by_current[("a1", 5)] == [("a1", 5), ("a1", 3)]
    assert by_current[("a1", 3)] == [("a1", 3)]
    assert by_current[("a2", 2)] == [("a2", 2)]
    # Questions keep manifest order; every row of a question is a query row.
    assert [q.current.frame for q in split.questions][:4] == [6, 3, 5, 8]
    assert all(r.split == "query" for q in split.questions for r in q.rows)
    assert_no_gallery_photo(split)
    # a1/3, a1/5 and the four lone query frames of the other walks are short.
    assert split.details["short_sequences"] == 6
    assert split.details["lengths"] == {1: 5, 2: 1, 3: 2}


def test_sequences_need_walk_and_frame(tmp_path: Path) -> None:
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,tag,split\na.jpg,A,gallery\nb.jpg,A,query\n", encoding="utf-8")
    rows = read_manifest(manifest)
    assert len(stride_split(rows).questions) == 1
    with pytest.raises(ValueError, match="line 3: sequences need"):
        stride_split(rows, sequence=2)
    with pytest.raises(ValueError, match="sequence must be"):
        stride_split(rows, sequence=0)


def test_a_photo_in_both_sides_is_refused(tmp_path: Path) -> None:
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,tag,split\na.jpg,A,gallery\na.jpg,A,query\n", encoding="utf-8")
    with pytest.raises(ValueError, match="also in the gallery"):
        stride_split(read_manifest(manifest))


def test_held_out_walk_choice(rows: list[ManifestRow]) -> None:
    # A: a1 has 7 frames, a2 has 3. B: b9 and b10 tie at 2; "b10" < "b9" as strings.
    # C: one walk only, never held out.
    assert held_out_walks(rows) == {"A": "a1", "B": "b10"}


def test_heldout_walk_split(rows: list[ManifestRow]) -> None:
    split = heldout_walk_split(rows, sequence=2)
    assert split.details["held_out"] == {"A": "a1", "B": "b10"}
    # Every frame of a held-out walk is asked, whatever its own split.
    assert sorted(ids([q.current for q in split.questions])) == sorted(
        [("a1", f) for f in (1, 2, 3, 4, 5, 6, 8)] + [("b10", 1), ("b10", 2)]
    )
    assert {r.walk for r in split.gallery} == {"a2", "b9", "c1"}
    assert len(split.gallery) == len(rows) - 9
    by_current = {(q.current.walk, q.current.frame): ids(q.rows) for q in split.questions}
    assert by_current[("a1", 8)] == [("a1", 8), ("a1", 6)]
    assert by_current[("a1", 1)] == [("a1", 1)]
    assert by_current[("b10", 2)] == [("b10", 2), ("b10", 1)]
    assert split.details["short_sequences"] == 2
    assert_no_gallery_photo(split)


def test_retrieval_split_uses_matches(tmp_path: Path) -> None:
    manifest = tmp_path / "m.csv"
    manifest.write_text(
        "path,tag,split,matches\nr0.jpg,c000,gallery,\nr1.jpg,c001,gallery,\n"
        "q0.jpg,c000,query,c000 c001\nq1.jpg,c001,query,\n",
        encoding="utf-8",
    )
    split = retrieval_split(read_manifest(manifest))
    assert len(split.gallery) == 2 and split.details["protocol"] == "retrieval"
    assert split.questions[0].accepted == frozenset({"c000", "c001"})
    assert split.questions[1].accepted == frozenset({"c001"})
    with pytest.raises(ValueError):
        retrieval_split(read_manifest(manifest), sequence=3)
    assert set(PROTOCOLS) == {"stride", "heldout-walk", "retrieval"}


@pytest.mark.skipif(not (DATASETS / "ie-tower-dev" / "manifest.csv").exists(), reason="shared datasets absent")
def test_ie_tower_manifest() -> None:
    rows = read_manifest(DATASETS / "ie-tower-dev" / "manifest.csv")
    assert len(rows) == 1528
    assert len({r.tag for r in rows}) == 59
    assert all(r.path.exists() for r in rows)
    assert all(r.floor is not None and r.walk and r.frame is not None for r in rows)
    stride = stride_split(rows)
    assert stride.counts()["gallery"] == 1262 and stride.counts()["questions"] == 266
    triples = stride_split(rows, sequence=3)
    assert_no_gallery_photo(triples)
    assert all(len(q.rows) <= 3 for q in triples.questions)
    held = heldout_walk_split(rows, sequence=3)
    assert len(held.details["held_out"]) == 10
    assert "floor10/hallway" in held.details["held_out"]
    assert len(held.gallery) + len(held.questions) == len(rows)
    assert_no_gallery_photo(held)


@pytest.mark.skipif(not (DATASETS / "corridor" / "manifest.csv").exists(), reason="shared datasets absent")
def test_corridor_manifest() -> None:
    rows = read_manifest(DATASETS / "corridor" / "manifest.csv")
    split = retrieval_split(rows)
    assert split.counts()["gallery"] == 111 and split.counts()["questions"] == 111
    assert all(r.path.exists() for r in rows)
    assert split.questions[0].accepted == frozenset({"c000", "c001", "c002"})
    assert split.questions[5].accepted == frozenset({"c003", "c004", "c005", "c006", "c007"})
    assert held_out_walks(rows) == {}


def test_heldout_walk_split_refuses_a_photo_in_both_sides(tmp_path: Path) -> None:
    # The same file under two walks: held out in one, mapped in the other. The module promises
    # every protocol refuses that, or the evaluation would ask a photo the map already holds.
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,tag,walk,frame\na.jpg,A,w1,1\na.jpg,A,w2,1\n", encoding="utf-8")
    with pytest.raises(ValueError, match="also in the gallery"):
        heldout_walk_split(read_manifest(manifest))


def test_stride_counts_the_rows_it_ignores(tmp_path: Path) -> None:
    # Rows of neither split are left out; the report says how many, so a mistyped split shows.
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,tag,split\na.jpg,A,gallery\nb.jpg,A,query\nc.jpg,A,train\nd.jpg,A,\n", encoding="utf-8")
    split = stride_split(read_manifest(manifest))
    assert split.counts() == {"gallery": 1, "questions": 1, "short_sequences": 0}
    assert split.details["ignored"] == 2


def test_rows_without_a_walk_are_not_a_walk(tmp_path: Path) -> None:
    # Photos uploaded one by one (no walk) must not make a single-walk tag look filmed twice
    # and have its only walk taken out of the map.
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,tag,walk,frame\na.jpg,A,,\nb.jpg,A,w1,1\nc.jpg,A,w1,2\n", encoding="utf-8")
    rows = read_manifest(manifest)
    assert held_out_walks(rows) == {}
    assert heldout_walk_split(rows).questions == []
