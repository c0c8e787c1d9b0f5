"""Read a manifest (``wayfinder eval`` and ``wayfinder import``): one CSV row per image.

Columns (header names, any order; extra columns are ignored):

- ``path`` (required): the image file, relative to the manifest's folder or absolute;
- ``tag`` (required): the place the image shows, e.g. ``floor10/hallway``;
- ``split`` (optional): ``gallery`` or ``query`` in the shared datasets;
- ``walk`` (optional): the walk-through (video) the frame comes from;
- ``frame`` (optional, int): the frame's position in its walk;
- ``floor`` (optional, int): the level; left ``None`` when absent, so that the caller can
  take it from the building graph instead;
- ``matches`` (optional): the accepted tags for a question, separated by spaces, ``;`` or
  ``|`` (the Corridor manifest uses spaces: ``c000 c001 c002``).

Empty cells read as ``None`` (or ``()`` for ``matches``). An unreadable or non-UTF-8 file, a
missing required column, an empty ``path`` or ``tag``, a path holding a NUL or a value that is
not an integer raises ``ManifestError`` (a ``ValueError``) naming the manifest and the line.

One reader serves ``wayfinder eval`` and ``wayfinder import``; the import adds its own checks
on the files (``app/cli/inputs.py``).
"""

from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

__all__ = ["ManifestRow", "ManifestError", "read_manifest", "REQUIRED_COLUMNS", "OPTIONAL_COLUMNS"]

REQUIRED_COLUMNS = ("path", "tag")
OPTIONAL_COLUMNS = ("split", "walk", "frame", "floor", "matches")

_MATCH_SEPARATORS = re.compile(r"[;|\s]+")


class ManifestError(ValueError):
    """A manifest that cannot be read, named with its line."""


@dataclass(frozen=True)
class ManifestRow:
    """One image of a manifest. ``path`` is absolute (resolved against the manifest's folder);
    ``line`` is the row's line number in the CSV, for messages."""

    path: Path
    tag: str
    split: str | None = None
    walk: str | None = None
    frame: int | None = None
    floor: int | None = None
    matches: tuple[str, ...] = ()
    line: int = 0
    #: The ``path`` cell as written, for messages.
    written: str = field(default="", compare=False)

    @property
    def accepted(self) -> frozenset[str]:
        """The tags that count as a correct answer: ``matches`` when given, else ``{tag}``."""
        return frozenset(self.matches) if self.matches else frozenset({self.tag})


def _cell(record: dict[str, str | None], column: str) -> str | None:
    value = record.get(column)
    if value is None:
        return None
    value = value.strip()
    return value or None


def _integer(value: str | None, column: str, where: str) -> int | None:
    if value is None:
        return None
    try:
        return int(value)
    except ValueError:
        raise ManifestError(f"{where}: {column} {value!r} is not an integer") from None


def _text(manifest: Path) -> str:
    try:
        # utf-8-sig: a spreadsheet's CSV export starts with a byte-order mark.
        with manifest.open(encoding="utf-8-sig", newline="") as handle:
            return handle.read()
    except OSError as exc:
        raise ManifestError(f"{manifest}: cannot read the manifest: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ManifestError(f"{manifest}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def read_manifest(path: str | PathLike[str]) -> list[ManifestRow]:
    """Parse the manifest at ``path`` into rows, in file order. Raises ``ManifestError``."""
    manifest = Path(path)
    folder = manifest.resolve().parent
    rows: list[ManifestRow] = []
    reader = csv.DictReader(io.StringIO(_text(manifest), newline=""))
    header = [name.strip() for name in (reader.fieldnames or [])]
    missing = [column for column in REQUIRED_COLUMNS if column not in header]
    if missing:
        raise ManifestError(f"{manifest} line 1: missing required column(s) {', '.join(missing)}")
    reader.fieldnames = header
    for record in reader:
        where = f"{manifest} line {reader.line_num}"
        image = _cell(record, "path")
        tag = _cell(record, "tag")
        if image is None or tag is None:
            raise ManifestError(f"{where}: empty {'path' if image is None else 'tag'}")
        if "\0" in image:
            raise ManifestError(f"{where}: the path holds a NUL character")
        matches = _cell(record, "matches")
        rows.append(
            ManifestRow(
                path=(folder / image).resolve(),
                tag=tag,
                split=_cell(record, "split"),
                walk=_cell(record, "walk"),
                frame=_integer(_cell(record, "frame"), "frame", where),
                floor=_integer(_cell(record, "floor"), "floor", where),
                matches=tuple(t for t in _MATCH_SEPARATORS.split(matches) if t) if matches else (),
                line=reader.line_num,
                written=image,
            )
        )
    return rows
