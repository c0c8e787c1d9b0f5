"""The files a command is given, read and checked before anything is created: the
manifest's images for ``import``, a graph document, a walk's video or frames."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from app.cli.common import CliError, read_text

if TYPE_CHECKING:
    from app.evaluation.manifest import ManifestRow
    from app.schemas.graph import GraphIn

__all__ = ["import_rows", "read_graph", "WalkInputs", "walk_inputs"]

_FRAME_SUFFIXES = (".jpg", ".jpeg", ".png")


def import_rows(manifest: Path, allow_outside: bool = False, split: str | None = None) -> list[ManifestRow]:
    """The rows of ``manifest`` (``app.evaluation.manifest``) to store, those of ``split``
    when given, checked: there is at least one, each file exists, stays in the manifest's
    folder (absolute paths, ``..`` and symlinks out of it are refused unless
    ``allow_outside``), and is on one tag, walk and frame. Raises ``CliError``; warns on
    stderr when the manifest has several splits and ``split`` picks none."""
    from app.evaluation.manifest import ManifestError, read_manifest

    try:
        rows = read_manifest(manifest)
    except ManifestError as exc:
        raise CliError(str(exc)) from None
    if not rows:
        raise CliError(f"{manifest}: no image rows, only a header: nothing to import")
    splits = ", ".join(sorted(repr(name) if name else "(blank)" for name in {row.split for row in rows}))
    if split is not None:
        rows = [row for row in rows if row.split == split]
        if not rows:
            raise CliError(f"{manifest}: no row has split {split!r} (its splits: {splits})")
    elif len({row.split for row in rows}) > 1:
        print(
            f"wayfinder: warning: {manifest} has the splits {splits} and every row is imported; "
            "pass --split (e.g. --split gallery) to map one of them",
            file=sys.stderr,
        )
    root = manifest.resolve().parent
    first_line_of: dict[Path, ManifestRow] = {}
    for row in rows:
        where, raw = f"{manifest} line {row.line}", row.written
        if Path(raw).is_absolute() and not allow_outside:
            raise CliError(f"{where}: absolute path {raw!r} refused; pass --allow-outside to accept it")
        if not allow_outside and not row.path.is_relative_to(root):
            raise CliError(f"{where}: {raw!r} leads outside {root}; pass --allow-outside to accept it")
        if not row.path.is_file():
            raise CliError(f"{where}: no such file {raw!r}")
        earlier = first_line_of.setdefault(row.path, row)
        if (earlier.tag, earlier.walk, earlier.frame) != (row.tag, row.walk, row.frame):
            # One file is stored once: which of two tags it would keep is a guess.
            raise CliError(
                f"{where}: {raw!r} is also on line {earlier.line} with another "
                f"tag, walk or frame ({earlier.tag!r} there, {row.tag!r} here)"
            )
    return rows


def read_graph(path: Path) -> GraphIn:
    """The graph document in ``path``, checked as ``PUT /graph`` checks it, so a bad file
    is reported before anything is created. Raises ``CliError`` naming the file."""
    from pydantic import ValidationError

    from app.errors import InvalidGraph
    from app.schemas.graph import GraphIn
    from app.services import graph

    text = read_text(path, "graph")
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CliError(f"{path}:{exc.lineno}:{exc.colno}: the graph is not valid JSON: {exc.msg}") from None
    try:
        body = GraphIn.model_validate(document)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(part) for part in error['loc']) or 'graph'}: {error['msg']}" for error in exc.errors()
        )
        raise CliError(f"{path}: invalid graph: {problems}") from None
    try:
        graph.validate_graph(*graph.specs_of(body))
    except InvalidGraph as exc:
        raise CliError(f"{path}: invalid graph: {exc.detail}") from None
    return body


@dataclass(frozen=True)
class WalkInputs:
    """A walk as ``POST /walks`` takes it: a video ``(name, bytes)`` or frames, the
    segments' JSON text, the form's tag, name and propose, and the proposal's scale (the
    pedometer's steps for the whole walk, or metres a step)."""

    video: tuple[str, bytes] | None
    frames: list[tuple[str, bytes]] | None
    segments: str | None
    tag: str | None
    name: str | None
    propose: bool
    steps: int | None = None
    step_length_m: float | None = None


def walk_inputs(args: argparse.Namespace) -> WalkInputs:
    """The walk ``wayfinder walk``'s arguments name, read and checked."""
    if not args.path.exists():
        raise CliError(f"no such file or folder {args.path}")
    if args.propose and (args.tag or args.segments):
        raise CliError("--propose takes an untagged walk: leave out --tag and --segments")
    if not args.propose and not (args.tag or args.segments):
        raise CliError("give --tag (and/or --segments), or --propose")
    segments = read_text(args.segments, "segments") if args.segments else None
    video, frames = None, None
    if args.path.is_dir():
        frames = [
            (p.name, p.read_bytes())
            for p in sorted(args.path.iterdir())
            if p.is_file() and p.suffix.lower() in _FRAME_SUFFIXES
        ]
        if not frames:
            raise CliError(f"{args.path} holds no .jpg/.jpeg/.png frames")
    else:
        video = (args.path.name, args.path.read_bytes())
    return WalkInputs(video, frames, segments, args.tag, args.name, args.propose, args.steps, args.step_length)
