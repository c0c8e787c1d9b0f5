"""Manifest parsing: columns, separators, paths, and errors that name the line."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.evaluation.manifest import read_manifest


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_reads_all_columns_and_resolves_paths(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    manifest = write(
        tmp_path / "sub" / "m.csv",
        "path,tag,floor,area,walk,frame,split,matches\n"
        "img/a.jpg,floor1/hall,1,hall,w1,3,gallery,\n"
        "img/b.jpg,floor1/hall,,hall,,,query,floor1/hall;floor2/hall|floor3/hall  floor4/hall\n",
    )
    first, second = read_manifest(manifest)
    assert first.path == (tmp_path / "sub" / "img" / "a.jpg").resolve()
    assert first.path.is_absolute()
    assert (first.tag, first.split, first.walk, first.frame, first.floor) == ("floor1/hall", "gallery", "w1", 3, 1)
    assert first.matches == () and first.accepted == frozenset({"floor1/hall"})
    assert first.line == 2 and second.line == 3
    assert (second.walk, second.frame, second.floor) == (None, None, None)
    assert second.matches == ("floor1/hall", "floor2/hall", "floor3/hall", "floor4/hall")
    assert second.accepted == frozenset(second.matches)


def test_only_required_columns(tmp_path: Path) -> None:
    rows = read_manifest(write(tmp_path / "m.csv", "tag,path\nA,x.jpg\n"))
    assert rows[0].tag == "A" and rows[0].split is None and rows[0].matches == ()


def test_missing_required_column_names_line_one(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"line 1: missing required column\(s\) tag"):
        read_manifest(write(tmp_path / "m.csv", "path,split\nx.jpg,gallery\n"))


def test_bad_integer_names_the_line(tmp_path: Path) -> None:
    text = "path,tag,frame\na.jpg,A,1\nb.jpg,A,two\n"
    with pytest.raises(ValueError, match=r"line 3: frame 'two' is not an integer"):
        read_manifest(write(tmp_path / "m.csv", text))
    with pytest.raises(ValueError, match=r"line 2: floor '1.5'"):
        read_manifest(write(tmp_path / "n.csv", "path,tag,floor\na.jpg,A,1.5\n"))


def test_empty_tag_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"line 2: empty tag"):
        read_manifest(write(tmp_path / "m.csv", "path,tag\na.jpg,\n"))
