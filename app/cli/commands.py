"""The ``wayfinder`` subcommands: for each, a function that adds its arguments to its
parser and a function that runs it and returns the exit code, paired in ``SUBCOMMANDS``.

``import``, ``train``, ``walk`` and ``coverage`` work on ``WAYFINDER_DATABASE_URL`` directly
(``LocalBackend``) or, with ``--url``, against a running server with the admin token
(``RemoteBackend``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.cli.common import CliError, progress_bar
from app.cli.inputs import import_rows, read_graph, walk_inputs
from app.cli.local import LocalBackend
from app.cli.parser import VOCABULARY_SIZE, Configure, Run, add_remote_options
from app.cli.remote import RemoteBackend, admin_token
from app.cli.serve import configure_serve, configure_worker, run_serve, run_worker
from app.client import HttpError

if TYPE_CHECKING:
    from app.evaluation.manifest import ManifestRow

__all__ = ["SUBCOMMANDS"]


def _backend(args: argparse.Namespace) -> LocalBackend | RemoteBackend:
    return RemoteBackend(args.url, args.token) if args.url else LocalBackend()


# ---------------------------------------------------------------- import


def configure_import(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("building", help="building name (created if missing) or numeric id")
    parser.add_argument("manifest", type=Path, help="CSV with path,tag and optional walk,frame,split columns")
    parser.add_argument("--graph", type=Path, help="graph.json to PUT before importing")
    parser.add_argument("--train", action="store_true", help="train after importing")
    parser.add_argument(
        "--vocabulary-size",
        type=VOCABULARY_SIZE,
        default=None,
        help="words k for --train (default: from the descriptors)",
    )
    parser.add_argument("--batch", type=int, default=16, help="images per transaction / request")
    parser.add_argument(
        "--split",
        help="import only the rows of this split (e.g. gallery: a query split's photos are the questions, not the map)",
    )
    parser.add_argument(
        "--allow-outside", action="store_true", help="accept manifest paths outside the manifest's folder"
    )
    add_remote_options(parser)


def run_import(args: argparse.Namespace) -> int:
    if args.batch < 1:
        raise CliError("--batch must be at least 1")
    # Both files are read and checked first: a mistake in either creates no building.
    rows = import_rows(args.manifest, allow_outside=args.allow_outside, split=args.split)
    body = read_graph(args.graph) if args.graph else None
    if body is not None:
        _refuse_unknown_tags(rows, {node.tag for node in body.nodes}, f"the nodes of {args.graph}", "")
    backend = _backend(args)
    try:
        # A new building needs its graph: without one every tag would be unknown.
        try:
            building_id = backend.building(args.building, create=body is not None)
        except CliError as exc:
            raise CliError(f"{exc}; pass --graph to create it with its places") from None
        if body is not None:
            backend.put_graph(building_id, body)
        _refuse_unknown_tags(rows, backend.tags(building_id), f"nodes of building {building_id}", "; pass --graph")
        from app.services import images as images_service

        stored = duplicates = 0
        failed: list[str] = []
        started = time.perf_counter()
        with (
            ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool,
            progress_bar(len(rows), "img", "importing") as bar,
        ):
            for batch in images_service.walk_batches(rows, args.batch, lambda row: row.frame):
                for part, outcome in _upload_batch(backend, building_id, batch, pool):
                    if isinstance(outcome, Exception):
                        failed.append(f"{part.path} (line {part.line}): {outcome}")
                    elif outcome:
                        duplicates += 1
                    else:
                        stored += 1
                bar.update(len(batch))
        seconds = time.perf_counter() - started
        print(
            f"building {building_id}: {stored} stored, {duplicates} already there, {len(failed)} failed "
            f"in {seconds:.1f}s ({len(rows) / max(seconds, 1e-9):.1f} images/s)",
            file=sys.stderr,
        )
        for line in failed:
            print(f"  failed: {line}", file=sys.stderr)
        if args.train:
            result = backend.train(building_id, args.vocabulary_size)
            print(json.dumps(result))
        return 1 if failed else 0
    finally:
        backend.close()


def _refuse_unknown_tags(rows: list[ManifestRow], known: set[str], what: str, hint: str) -> None:
    unknown = sorted({row.tag for row in rows} - known)
    if unknown:
        raise CliError(
            f"{len(unknown)} manifest tag(s) are not {what}: "
            f"{', '.join(unknown[:5])}{' ...' if len(unknown) > 5 else ''}{hint}"
        )


def _upload_batch(backend, building_id: int, batch: list[ManifestRow], pool) -> list[tuple[ManifestRow, Any]]:
    """Upload a batch; if it is refused (all or nothing), retry file by file to name the bad ones."""
    from app.errors import WayfinderError

    try:
        return list(zip(batch, backend.upload(building_id, batch, pool), strict=True))
    except (WayfinderError, HttpError) as exc:
        if len(batch) == 1:
            return [(batch[0], exc)]
    return [pair for row in batch for pair in _upload_batch(backend, building_id, [row], pool)]


# ---------------------------------------------------------------- train


def configure_train(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("building", help="building name or numeric id")
    parser.add_argument(
        "--vocabulary-size",
        type=VOCABULARY_SIZE,
        default=None,
        help="words k (default: chosen from the descriptor count)",
    )
    parser.add_argument(
        "--mode",
        choices=("full", "incremental"),
        default="full",
        help="full: new vocabulary; incremental: add new and drop deleted images on the serving index's vocabulary",
    )
    add_remote_options(parser)


def run_train(args: argparse.Namespace) -> int:
    if args.mode == "incremental" and args.vocabulary_size is not None:
        raise CliError("--vocabulary-size applies to a full training; an incremental one keeps the vocabulary")
    backend = _backend(args)
    try:
        building_id = backend.building(args.building, create=False)
        print(json.dumps(backend.train(building_id, args.vocabulary_size, args.mode)))
        return 0
    finally:
        backend.close()


# ---------------------------------------------------------------- eval


def configure_eval(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("manifest", type=Path, help="CSV with path,tag,split and optional walk,frame,floor,matches")
    parser.add_argument("--graph", type=Path, help="graph.json (default: one node per manifest tag, no edges)")
    parser.add_argument(
        "--protocol",
        default="stride",
        choices=["stride", "heldout-walk", "retrieval", "journey"],
        help="stride: the manifest's gallery/query split; heldout-walk: each tag's longest walk asks, the rest "
        "maps; retrieval: the split, each question judged by its matches; journey: frames replayed as "
        "journeys between places of the graph (in process)",
    )
    parser.add_argument(
        "--tests",
        default=None,
        help="comma-separated tests, 'none', or 'ablation' (every subset); default: all that apply",
    )
    parser.add_argument("--sequence", type=int, default=1, help="photos per question (current + N-1 earlier)")
    parser.add_argument(
        "--scorers",
        default="tfidf",
        help="comma-separated: tfidf, fabmap, and in process fabmap_image / fabmap_tag (places "
        "per image or per tag); several are compared on one map",
    )
    parser.add_argument("--distractors", type=Path, help="folder of images (or a manifest) from somewhere else")
    parser.add_argument("--out", type=Path, default=Path("eval-out"), help="report folder")
    parser.add_argument(
        "--vocabulary-size", type=VOCABULARY_SIZE, default=None, help="words k (default: from the descriptors)"
    )
    parser.add_argument("--limit", type=int, default=None, help="ask at most N questions (evenly spaced)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    journey = parser.add_argument_group("journey protocol")
    journey.add_argument("--journeys", type=int, default=60, help="journeys to replay")
    journey.add_argument("--seed", type=int, default=0, help="the journey generator's seed")
    journey.add_argument(
        "--journey-variant",
        choices=["stride", "heldout"],
        default="stride",
        help="stride: query frames against the gallery; heldout: each multi-walk place's held-out walk",
    )
    journey.add_argument(
        "--known",
        default="start",
        help="what a journey is told at its start: start, floor, none, a comma-separated list, or all "
        "(one map, each replayed)",
    )
    journey.add_argument("--off-route-share", type=float, default=0.25, help="share of journeys that leave their route")
    journey.add_argument("--frames-per-place", type=int, default=3, help="consecutive frames per place")
    add_remote_options(parser)


def run_eval(args: argparse.Namespace) -> int:
    from app.evaluation.runner import EvalOptions
    from app.evaluation.runner import run_eval as evaluate

    token = admin_token(args.token) if args.url else args.token or os.environ.get("WAYFINDER_ADMIN_TOKEN")
    try:
        evaluate(
            EvalOptions(
                manifest=args.manifest,
                graph=args.graph,
                protocol=args.protocol,
                tests=args.tests,
                sequence=args.sequence,
                distractors=args.distractors,
                url=args.url,
                token=token,
                out=args.out,
                vocabulary_size=args.vocabulary_size,
                limit=args.limit,
                progress=not args.no_progress,
                scorers=args.scorers,
                journeys=args.journeys,
                seed=args.seed,
                journey_variant=args.journey_variant,
                known=args.known,
                off_route_share=args.off_route_share,
                frames_per_place=args.frames_per_place,
            )
        )
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        raise CliError(str(exc)) from exc
    return 0


# ---------------------------------------------------------------- coverage


def configure_coverage(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("building", help="building name or numeric id")
    parser.add_argument("--per-place", type=int, default=None, help="images sampled per place (default: 20)")
    parser.add_argument("--json", action="store_true", help="print the whole report as JSON")
    add_remote_options(parser)


def run_coverage(args: argparse.Namespace) -> int:
    from app.evaluation.report import format_coverage_report

    params = {"per_place": args.per_place} if args.per_place else {}
    backend = _backend(args)
    try:
        building_id = backend.building(args.building, create=False)
        report = backend.coverage(building_id, params)
    finally:
        backend.close()
    print(json.dumps(report, indent=2) if args.json else format_coverage_report(report))
    return 0


# ---------------------------------------------------------------- backup / restore


def configure_backup(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", type=Path, help="file to write (replaced atomically if it exists)")


def _sqlite_settings(action: str, postgres_hint: str):
    """The settings, if they name an SQLite database (backup and restore are SQLite's)."""
    from app.config import Settings

    settings = Settings()
    if not settings.database_url.startswith("sqlite"):
        raise CliError(f"{action} is built in for SQLite only; for PostgreSQL use {postgres_hint}")
    return settings


def run_backup(args: argparse.Namespace) -> int:
    from app.services.backup import backup_database

    settings = _sqlite_settings("backup", 'pg_dump (e.g. pg_dump -Fc -f wayfinder.dump "$DATABASE") and pg_restore')
    print(f"backed up {settings.database_url} to {backup_database(settings.database_url, args.path).describe()}")
    return 0


def configure_restore(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", type=Path, help="a file written by `wayfinder backup`")


def run_restore(args: argparse.Namespace) -> int:
    from app.services.backup import restore_database

    settings = _sqlite_settings("restore", "pg_restore")
    summary = restore_database(args.path, settings.database_url)
    print(f"restored {args.path} into {summary.describe()}")
    return 0


# ---------------------------------------------------------------- walk


def configure_walk(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "path", type=Path, help="a walk-through video (MP4/MOV/AVI/MKV), or a folder of JPEG/PNG frames (in name order)"
    )
    parser.add_argument("--building", required=True, help="building name or numeric id")
    parser.add_argument("--tag", help="the place the walk shows (default for frames outside --segments)")
    parser.add_argument(
        "--segments", type=Path, help='JSON file [{"start_s", "end_s", "tag"}] for a walk past several places'
    )
    parser.add_argument(
        "--propose",
        action="store_true",
        help="untagged walk on a trained building: propose segments (confirm them via the API)",
    )
    parser.add_argument("--name", help="the walk's name (default walk-<id>)")
    parser.add_argument("--steps", type=int, help="--propose: the pedometer's step count for the whole walk")
    parser.add_argument("--step-length", type=float, help="--propose: metres a step (default 0.7)")
    parser.add_argument(
        "--graph-out", type=Path, help="--propose: write the proposal as graph JSON here (default walk-<id>-graph.json)"
    )
    add_remote_options(parser)


def run_walk(args: argparse.Namespace) -> int:
    inputs = walk_inputs(args)
    backend = _backend(args)
    try:
        result = backend.walk(backend.building(args.building, create=False), inputs)
    finally:
        backend.close()
    if args.propose:
        from app.services import walk_proposal

        print("\n".join(walk_proposal.proposal_lines(result)), file=sys.stderr)
        graph_out = args.graph_out or Path(f"walk-{result['walk_id']}-graph.json")
        graph_out.write_text(json.dumps(walk_proposal.proposal_graph(result), indent=2) + "\n")
        print(
            f"walk {result['walk_id']}: {len(result['segments'])} proposed segments, graph to review in {graph_out}; "
            f"confirm with POST /v1/buildings/<id>/walks/{result['walk_id']}/confirm",
            file=sys.stderr,
        )
    else:
        print(
            f"walk {result['walk_id']}: {result['frames_kept']} key frames of {result['frames_seen']} frames; "
            f"{result['stored']} stored, {result['duplicates']} already there",
            file=sys.stderr,
        )
    print(json.dumps(result))
    return 0


# ---------------------------------------------------------------- the table

SUBCOMMANDS: dict[str, tuple[str, Configure, Run]] = {
    "serve": ("migrate the database to head, then serve HTTP", configure_serve, run_serve),
    "worker": ("run queued jobs beside servers started with WAYFINDER_RUN_JOBS=false", configure_worker, run_worker),
    "import": ("bulk-load a manifest of images (safe to re-run)", configure_import, run_import),
    "train": ("train a building's index", configure_train, run_train),
    "eval": ("evaluate accuracy on a manifest (temporary building, or --url)", configure_eval, run_eval),
    "coverage": ("per-place coverage and distinctiveness of a trained building", configure_coverage, run_coverage),
    "backup": ("copy the SQLite database consistently while the service runs", configure_backup, run_backup),
    "restore": (
        "replace the SQLite database with a checked backup (stop the server first)",
        configure_restore,
        run_restore,
    ),
    "walk": ("map a walk-through video or frame folder by key frames (or --propose places)", configure_walk, run_walk),
}
