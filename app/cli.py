"""The ``wayfinder`` command: serve, import, train.

Each subcommand is a pair in ``SUBCOMMANDS``: a function that adds its arguments
to its parser, and a function that runs it and returns the exit code. Add a
command by adding a pair.

``import`` and ``train`` work on ``WAYFINDER_DATABASE_URL`` directly (local mode)
or, with ``--url``, against a running server with the admin token.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import secrets
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.remote import error_detail

if TYPE_CHECKING:
    from app.schemas.graph import GraphIn

__all__ = ["main", "SUBCOMMANDS", "ManifestRow", "read_manifest", "read_graph"]

Configure = Callable[[argparse.ArgumentParser], None]
Run = Callable[[argparse.Namespace], int]


class CliError(Exception):
    """A problem to report in one line and exit with status 2."""


# ---------------------------------------------------------------- argument types


def _bounded_int(low: int, high: int) -> Callable[[str], int]:
    """An argparse type: an integer in ``low..high``, or a usage error naming the range."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{value} is outside {low}..{high}")
        return value

    return parse


PORT = _bounded_int(0, 65535)
# The bounds of POST /train's vocabulary_size.
VOCABULARY_SIZE = _bounded_int(2, 200_000)


def _read_text(path: Path, what: str, encoding: str = "utf-8") -> str:
    """The text of the ``what`` file at ``path`` (newlines as written), or a ``CliError``
    naming the file when it cannot be read or is not UTF-8."""
    try:
        with path.open(encoding=encoding, newline="") as handle:
            return handle.read()
    except OSError as exc:
        raise CliError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise CliError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


# ---------------------------------------------------------------- manifest


@dataclass(frozen=True)
class ManifestRow:
    line: int
    path: Path
    tag: str
    walk: str | None
    order: int | None


def read_manifest(manifest: Path, allow_outside: bool = False) -> list[ManifestRow]:
    """Rows of a ``path,tag[,walk][,frame]`` CSV; paths are relative to its folder.

    Refuses absolute paths, ``..`` and symlinks that lead out of the folder unless
    ``allow_outside``; refuses missing files. Raises ``CliError``.
    """
    root = manifest.resolve().parent
    # utf-8-sig: a spreadsheet's CSV export starts with a byte-order mark.
    reader = csv.DictReader(io.StringIO(_read_text(manifest, "manifest", encoding="utf-8-sig"), newline=""))
    missing = {"path", "tag"} - set(reader.fieldnames or [])
    if missing:
        raise CliError(f"{manifest}: missing column(s) {', '.join(sorted(missing))}")
    rows: list[ManifestRow] = []
    first_line_of: dict[Path, ManifestRow] = {}
    for line, record in enumerate(reader, start=2):
        raw, tag = (record.get("path") or "").strip(), (record.get("tag") or "").strip()
        if not raw or not tag:
            raise CliError(f"{manifest}:{line}: path and tag are required")
        if "\0" in raw:
            raise CliError(f"{manifest}:{line}: the path holds a NUL character")
        candidate = Path(raw)
        if candidate.is_absolute() and not allow_outside:
            raise CliError(f"{manifest}:{line}: absolute path {raw!r} refused (use --allow-outside)")
        resolved = (root / candidate).resolve()
        if not allow_outside and not resolved.is_relative_to(root):
            raise CliError(f"{manifest}:{line}: {raw!r} leads outside {root} (use --allow-outside)")
        if not resolved.is_file():
            raise CliError(f"{manifest}:{line}: no such file {raw!r}")
        frame = (record.get("frame") or "").strip()
        try:
            order = int(frame) if frame else None
        except ValueError:
            raise CliError(f"{manifest}:{line}: frame {frame!r} is not an integer") from None
        row = ManifestRow(line, resolved, tag, (record.get("walk") or "").strip() or None, order)
        earlier = first_line_of.setdefault(resolved, row)
        if (earlier.tag, earlier.walk, earlier.order) != (row.tag, row.walk, row.order):
            # One file is stored once: which of two tags it would keep is a guess.
            raise CliError(
                f"{manifest}:{line}: {raw!r} is also on line {earlier.line} with another "
                f"tag, walk or frame ({earlier.tag!r} there, {tag!r} here)"
            )
        rows.append(row)
    return rows


def read_graph(path: Path) -> GraphIn:
    """The graph document in ``path``, checked as ``PUT /graph`` checks it, so a bad file
    is reported before anything is created. Raises ``CliError`` naming the file."""
    from pydantic import ValidationError

    from app.errors import InvalidGraph
    from app.schemas.graph import GraphIn
    from app.services import graph

    text = _read_text(path, "graph")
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


def _progress_bar(total: int, unit: str, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, dynamic_ncols=True)


# ---------------------------------------------------------------- local mode


class _Local:
    """The services on ``WAYFINDER_DATABASE_URL``, migrated first."""

    def __init__(self) -> None:
        from app.config import Settings
        from app.db import create_engine_from_settings, create_session_factory, migrate_to_head
        from app.process import prepare_compute_process

        self.settings = Settings()
        # Training and walks compute here, in this process, as they would in the server.
        prepare_compute_process(self.settings)
        migrate_to_head(self.settings.database_url)
        self.engine = create_engine_from_settings(self.settings)
        self.session_factory = create_session_factory(self.engine)

    def close(self) -> None:
        self.engine.dispose()

    def building(self, ref: str, create: bool) -> int:
        from app.db import session_scope
        from app.errors import NotFound
        from app.services import buildings

        with session_scope(self.session_factory) as session:
            # isascii too: "²" is a digit to isdigit that int() refuses.
            if ref.isascii() and ref.isdigit():
                try:
                    return buildings.get_building(session, int(ref)).id
                except NotFound:
                    # No building has that id: it may be a building's name ("2024").
                    if (named := buildings.find_building(session, ref)) is None:
                        raise
                    return named.id
            found = buildings.find_building(session, ref)
            if found is not None:
                return found.id
            if not create:
                raise CliError(f"no building named {ref!r}")
            building = buildings.create_building(session, ref)
            print(f"created building {building.id} ({ref})", file=sys.stderr)
            return building.id

    def put_graph(self, building_id: int, body: GraphIn) -> None:
        from app.db import session_scope
        from app.services import graph

        with session_scope(self.session_factory) as session:
            graph.replace_graph(session, building_id, *graph.specs_of(body))

    def tags(self, building_id: int) -> set[str]:
        from app.services import graph

        with self.session_factory() as session:
            return set(graph.nodes_by_tag(session, building_id))

    def upload(self, building_id: int, rows: list[ManifestRow], pool: ThreadPoolExecutor) -> list[bool]:
        """Store one batch; returns ``duplicate`` per row."""
        from app.db import session_scope
        from app.services import images

        items = [images.IngestItem(str(r.path), r.path.read_bytes(), r.tag, r.walk, r.order) for r in rows]
        with session_scope(self.session_factory) as session:
            return [r.duplicate for r in images.ingest(session, self.settings, building_id, items, map_fn=pool.map)]

    def train(self, building_id: int, vocabulary_size: int | None, mode: str = "full") -> dict:
        from app.services.training import train_building, update_building

        with _progress_bar(100, "%", "training") as bar:

            def report(fraction: float, message: str) -> None:
                bar.set_postfix_str(message[:60])
                bar.n = round(100 * fraction)
                bar.refresh()

            if mode == "incremental":
                result, _ = update_building(self.session_factory, self.settings, building_id, report)
            else:
                result, _ = train_building(self.session_factory, self.settings, building_id, vocabulary_size, report)
            bar.n = 100
            bar.refresh()
        return result.to_dict()


# ---------------------------------------------------------------- server mode


class _Remote:
    """The admin HTTP API of a running server."""

    def __init__(self, url: str, token: str | None) -> None:
        import httpx

        token = token or os.environ.get("WAYFINDER_ADMIN_TOKEN")
        if not token:
            raise CliError("--url needs --token or WAYFINDER_ADMIN_TOKEN")
        self.http = httpx.Client(
            base_url=url.rstrip("/"),
            headers={"Authorization": f"Bearer {token}"},
            timeout=httpx.Timeout(300.0, connect=10.0),
        )

    def close(self) -> None:
        self.http.close()

    def _check(self, response) -> Any:
        if response.status_code >= 400:
            detail = error_detail(response)
            raise _RemoteError(response.status_code, str(detail))
        return response.json() if response.content else None

    def _named(self, name: str) -> int | None:
        for building in self._check(self.http.get("/v1/buildings"))["buildings"]:
            if building["name"] == name:
                return building["id"]
        return None

    def building(self, ref: str, create: bool) -> int:
        if ref.isascii() and ref.isdigit():  # as _Local.building
            response = self.http.get(f"/v1/buildings/{ref}")
            if response.status_code == 404 and (named := self._named(ref)) is not None:
                return named
            return self._check(response)["id"]
        if (named := self._named(ref)) is not None:
            return named
        if not create:
            raise CliError(f"no building named {ref!r}")
        building = self._check(self.http.post("/v1/buildings", json={"name": ref}))
        print(f"created building {building['id']} ({ref})", file=sys.stderr)
        return building["id"]

    def put_graph(self, building_id: int, body: GraphIn) -> None:
        document = body.model_dump(mode="json", by_alias=True)
        self._check(self.http.put(f"/v1/buildings/{building_id}/graph", json=document))

    def tags(self, building_id: int) -> set[str]:
        return {node["tag"] for node in self._check(self.http.get(f"/v1/buildings/{building_id}/graph"))["nodes"]}

    def upload(self, building_id: int, rows: list[ManifestRow], pool: ThreadPoolExecutor) -> list[bool]:
        first = rows[0]
        data: dict[str, str] = {"tag": first.tag}
        if first.walk is not None:
            data["walk"] = first.walk
        if first.order is not None:
            data["order"] = str(first.order)
        files = [("files", (r.path.name, r.path.read_bytes(), "application/octet-stream")) for r in rows]
        body = self._check(self.http.post(f"/v1/buildings/{building_id}/images", data=data, files=files))
        return [image["duplicate"] for image in body["images"]]

    def train(self, building_id: int, vocabulary_size: int | None, mode: str = "full") -> dict:
        body: dict[str, Any] = {"mode": mode} if mode != "full" else {"vocabulary_size": vocabulary_size}
        job_id = self._check(self.http.post(f"/v1/buildings/{building_id}/train", json=body))["job_id"]
        return self.follow_job(job_id, f"training (job {job_id})", f"training job {job_id}", 1.0)

    def follow_job(self, job_id: int, label: str, name: str, poll_s: float) -> dict:
        """Poll a job every ``poll_s`` seconds under a progress bar ``label``; its result
        when it succeeds, ``CliError`` naming it as ``name`` when it fails."""
        with _progress_bar(100, "%", label) as bar:
            while True:
                job = self._check(self.http.get(f"/v1/jobs/{job_id}"))
                bar.n = round(100 * job["progress"])
                bar.set_postfix_str((job["message"] or "")[:60])
                bar.refresh()
                if job["state"] == "succeeded":
                    return job["result"]
                if job["state"] == "failed":
                    raise CliError(f"{name} failed: {job['error']}")
                time.sleep(poll_s)


class _RemoteError(Exception):
    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status


def _backend(args: argparse.Namespace):
    return _Remote(args.url, args.token) if args.url else _Local()


def _add_remote_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", help="server base URL (default: work on WAYFINDER_DATABASE_URL directly)")
    parser.add_argument("--token", help="admin token for --url (default: $WAYFINDER_ADMIN_TOKEN)")


# ---------------------------------------------------------------- serve


def configure_serve(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=PORT, default=8000)


def run_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from app.config import Settings
    from app.db import migrate_to_head
    from app.main import create_app

    settings = Settings()
    if not settings.admin_token:
        token = secrets.token_urlsafe(32)
        settings = settings.model_copy(update={"admin_token": token})
        print(f"WAYFINDER_ADMIN_TOKEN was not set; the admin token for this run is: {token}", flush=True)
    migrate_to_head(settings.database_url)
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=settings.log_level)
    return 0


def configure_worker(parser: argparse.ArgumentParser) -> None:
    """No options: the database and the job timings come from WAYFINDER_* settings."""


def run_worker(args: argparse.Namespace) -> int:
    """Run queued jobs (trainings, walks) until SIGTERM or Ctrl-C, beside API servers
    started with WAYFINDER_RUN_JOBS=false (or as extra workers)."""
    import logging
    import signal
    import threading

    from app.config import Settings
    from app.db import create_engine_from_settings, create_session_factory, current_revision, head_revision
    from app.main import JOB_HANDLERS
    from app.process import prepare_compute_process
    from app.services.jobs import JobContext, make_runner
    from app.serving import IndexRegistry

    settings = Settings()
    prepare_compute_process(settings)
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    engine = create_engine_from_settings(settings)
    if current_revision(engine) != head_revision():
        engine.dispose()
        raise CliError("the database is not migrated to this version's head; start `wayfinder serve` once first")
    session_factory = create_session_factory(engine)
    registry = IndexRegistry(
        session_factory,
        settings.max_loaded_indexes,
        settings.index_poll_s,
        query_graph=settings.query_hnsw_ef_search > 0,
    )
    runner = make_runner(
        session_factory, JobContext(session_factory, settings, registry), JOB_HANDLERS, settings, in_server=False
    )
    stopping = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopping.set())
    runner.start()
    print(f"wayfinder worker: running jobs from {engine.url.render_as_string(hide_password=True)}", flush=True)
    try:
        stopping.wait()
    finally:
        runner.stop()
        engine.dispose()
    return 0


# ---------------------------------------------------------------- import


def configure_import(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("building", help="building name (created if missing) or numeric id")
    parser.add_argument("manifest", type=Path, help="CSV with path,tag and optional walk,frame columns")
    parser.add_argument("--graph", type=Path, help="graph.json to PUT before importing")
    parser.add_argument("--train", action="store_true", help="train after importing")
    parser.add_argument("--vocabulary-size", type=VOCABULARY_SIZE, default=None)
    parser.add_argument("--batch", type=int, default=16, help="images per transaction / request (default 16)")
    parser.add_argument(
        "--allow-outside", action="store_true", help="accept manifest paths outside the manifest's folder"
    )
    _add_remote_options(parser)


def run_import(args: argparse.Namespace) -> int:
    if args.batch < 1:
        raise CliError("--batch must be at least 1")
    # Both files are read and checked first: a mistake in either creates no building.
    rows = read_manifest(args.manifest, allow_outside=args.allow_outside)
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
            _progress_bar(len(rows), "img", "importing") as bar,
        ):
            for batch in images_service.walk_batches(rows, args.batch, lambda row: row.order):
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
    except (WayfinderError, _RemoteError) as exc:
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
        help="full: new vocabulary (default); incremental: add new and drop deleted images on the "
        "serving index's vocabulary",
    )
    _add_remote_options(parser)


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
    parser.add_argument("--protocol", default="stride", choices=["stride", "heldout-walk", "retrieval"])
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
        "per image or per tag); several are compared on one map (default tfidf)",
    )
    parser.add_argument("--distractors", type=Path, help="folder of images (or a manifest) from somewhere else")
    parser.add_argument("--out", type=Path, default=Path("eval-out"), help="report folder (default ./eval-out)")
    parser.add_argument("--vocabulary-size", type=VOCABULARY_SIZE, default=None)
    parser.add_argument("--limit", type=int, default=None, help="ask at most N questions (evenly spaced)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    _add_remote_options(parser)


def run_eval(args: argparse.Namespace) -> int:
    from app.evaluation.runner import EvalOptions
    from app.evaluation.runner import run_eval as evaluate

    token = args.token or os.environ.get("WAYFINDER_ADMIN_TOKEN")
    if args.url and not token:
        raise CliError("--url needs --token or WAYFINDER_ADMIN_TOKEN")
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
            )
        )
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        raise CliError(str(exc)) from exc
    return 0


# ---------------------------------------------------------------- coverage


def configure_coverage(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("building", help="building name or numeric id")
    parser.add_argument("--per-place", type=int, default=None, help="images sampled per place (default 20)")
    parser.add_argument("--json", action="store_true", help="print the whole report as JSON")
    _add_remote_options(parser)


def run_coverage(args: argparse.Namespace) -> int:
    from app.evaluation.report import format_coverage_report

    params = {"per_place": args.per_place} if args.per_place else {}
    if args.url:
        remote = _Remote(args.url, args.token)
        try:
            building_id = remote.building(args.building, create=False)
            report = remote._check(remote.http.get(f"/v1/buildings/{building_id}/coverage", params=params))
        finally:
            remote.close()
    else:
        from app.services.coverage import coverage_report_local

        local = _Local()
        try:
            building_id = local.building(args.building, create=False)
            report = coverage_report_local(local.session_factory, local.settings, building_id, **params)
        finally:
            local.close()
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

_FRAME_SUFFIXES = (".jpg", ".jpeg", ".png")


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
    _add_remote_options(parser)


def _walk_inputs(
    args: argparse.Namespace,
) -> tuple[tuple[str, bytes] | None, list[tuple[str, bytes]] | None, str | None]:
    """(video, frames, segments JSON text) from the command line."""
    if not args.path.exists():
        raise CliError(f"no such file or folder {args.path}")
    if args.propose and (args.tag or args.segments):
        raise CliError("--propose takes an untagged walk: leave out --tag and --segments")
    if not args.propose and not (args.tag or args.segments):
        raise CliError("give --tag (and/or --segments), or --propose")
    segments = _read_text(args.segments, "segments") if args.segments else None
    if args.path.is_dir():
        frames = [
            (p.name, p.read_bytes())
            for p in sorted(args.path.iterdir())
            if p.is_file() and p.suffix.lower() in _FRAME_SUFFIXES
        ]
        if not frames:
            raise CliError(f"{args.path} holds no .jpg/.jpeg/.png frames")
        return None, frames, segments
    return (args.path.name, args.path.read_bytes()), None, segments


def _walk_local(args: argparse.Namespace, video, frames, segments) -> dict:
    """Local mode: the request's validation and the job's work, in this process. The
    job row is claimed here (running) and its heartbeat stamped while the work runs, so a
    server on the same database leaves it alone (without the beat, a walk longer than
    ``WAYFINDER_JOB_STALE_S`` was taken for an abandoned job and run a second time)."""
    from app.db import session_scope
    from app.models import utcnow
    from app.services import jobs, walks
    from app.serving import IndexRegistry

    local = _Local()
    try:
        building_id = local.building(args.building, create=False)
        registry = IndexRegistry()
        if args.propose:
            registry.load_all(local.session_factory)
        with session_scope(local.session_factory) as session:
            walk = walks.create_walk(
                session,
                local.settings,
                registry,
                building_id,
                mode="propose" if args.propose else "map",
                tag=args.tag,
                segments=walks.parse_segments(segments),
                name=args.name,
                video_upload=walks.Upload(*video) if video else None,
                files=[walks.Upload(*f) for f in frames] if frames else None,
            )
            job = jobs.get_job(session, walk.job_id)
            started = utcnow()
            job.state, job.started_at, job.heartbeat_at, job.message = "running", started, started, "running in the CLI"
            spec = jobs.JobSpec(job.id, job.kind, building_id, dict(job.params), started)
        context = jobs.JobContext(local.session_factory, local.settings, registry)
        with _progress_bar(100, "%", f"walk {spec.params['walk_id']}") as bar:

            def report(fraction: float, message: str) -> None:
                bar.n = round(100 * fraction)
                bar.set_postfix_str(message[:60])
                bar.refresh()

            try:
                with jobs.heartbeat(local.session_factory, spec.id, started, local.settings.job_heartbeat_s):
                    result = walks.run_walk_job(context, spec, report)
            except Exception as exc:
                with session_scope(local.session_factory) as session:
                    failed = jobs.get_job(session, spec.id)
                    failed.state, failed.finished_at, failed.message = "failed", utcnow(), "failed"
                    failed.error = getattr(exc, "detail", None) or f"{type(exc).__name__}: {exc}"
                raise
        with session_scope(local.session_factory) as session:
            done = jobs.get_job(session, spec.id)
            done.state, done.finished_at, done.progress, done.message = "succeeded", utcnow(), 1.0, "done"
            done.result = result
        return result
    finally:
        local.close()


def _walk_remote(args: argparse.Namespace, video, frames, segments) -> dict:
    remote = _Remote(args.url, args.token)
    try:
        building_id = remote.building(args.building, create=False)
        data: dict[str, str] = {}
        for key, value in (
            ("tag", args.tag),
            ("segments", segments),
            ("walk", args.name),
            ("learn", "propose" if args.propose else None),
        ):
            if value is not None:
                data[key] = value
        parts = (
            [("video", (video[0], video[1], "application/octet-stream"))]
            if video
            else [("files", (name, content, "application/octet-stream")) for name, content in frames or []]
        )
        created = remote._check(remote.http.post(f"/v1/buildings/{building_id}/walks", data=data, files=parts))
        job_id, walk_id = created["job_id"], created["walk_id"]
        return remote.follow_job(job_id, f"walk {walk_id} (job {job_id})", f"walk job {job_id}", 0.5)
    finally:
        remote.close()


def run_walk(args: argparse.Namespace) -> int:
    video, frames, segments = _walk_inputs(args)
    result = (_walk_remote if args.url else _walk_local)(args, video, frames, segments)
    if args.propose:
        print(
            f"walk {result['walk_id']}: {len(result['segments'])} proposed segments; confirm with "
            f"POST /v1/buildings/<id>/walks/{result['walk_id']}/confirm",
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


# ---------------------------------------------------------------- entry point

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wayfinder", description="Wayfinder: visual indoor localization.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (help_text, configure, run) in SUBCOMMANDS.items():
        command = sub.add_parser(name, help=help_text, description=help_text)
        configure(command)
        command.set_defaults(run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    from app.errors import WayfinderError

    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except ValidationError as exc:  # Settings: a bad WAYFINDER_* value
        print(f"wayfinder: invalid configuration:\n{exc}", file=sys.stderr)
    except SettingsError as exc:  # Settings: a list value that is not JSON, say
        cause = f" ({exc.__cause__})" if exc.__cause__ else ""
        print(
            f"wayfinder: invalid configuration: {exc}{cause}; a list setting takes JSON, "
            """e.g. WAYFINDER_CORS_ORIGINS='["https://app.example"]'""",
            file=sys.stderr,
        )
    except (CliError, WayfinderError, _RemoteError) as exc:
        print(f"wayfinder: {exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("wayfinder: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
