"""Online backup and restore of the SQLite database.

``backup_database`` copies the live database with SQLite's backup API, which reads
one consistent snapshot even while the service writes (in WAL mode readers never
block writers). The copy is written to a temporary file beside the target, made a
self-contained rollback-journal database, checked with ``PRAGMA integrity_check``
and only then renamed over the target, so a failed or interrupted backup never
leaves a half-written file under the target's name.

``restore_database`` refuses anything but a sound Wayfinder database at the
current migration head or an older one this version knows. It copies it the same way
into a temporary file beside the live database, migrates that copy to the head when
it is older (so a backup taken before an upgrade still restores; a copy that fails to
migrate is removed and the live database is left as it was), renames it into place and
removes the old ``-wal``/``-shm`` files, which belong to the replaced database and would
corrupt the new one if replayed. Restore refuses while another process (a running
server) has the database open.

PostgreSQL is not handled here: use ``pg_dump`` / ``pg_restore``.
"""

from __future__ import annotations

import os
import sqlite3
import uuid
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path

from alembic.util import CommandError
from sqlalchemy import create_engine
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError

from app.db import current_revision, head_revision, known_revisions, migrate_to_head
from app.errors import Conflict, InvalidInput, NotFound
from app.models import Base

__all__ = [
    "BuildingSummary",
    "DatabaseSummary",
    "sqlite_file",
    "inspect_database",
    "backup_database",
    "restore_database",
]

_SQLITE_MAGIC = b"SQLite format 3\x00"


@dataclass(frozen=True)
class BuildingSummary:
    id: int
    name: str
    images: int
    index_version: int | None


@dataclass(frozen=True)
class DatabaseSummary:
    """What a database file holds: its size, schema revision and buildings."""

    path: Path
    size_bytes: int
    revision: str | None
    buildings: list[BuildingSummary]

    def describe(self) -> str:
        lines = [
            f"{self.path}: {self.size_bytes:,} bytes ({self.size_bytes / 1e6:.1f} MB), schema {self.revision}, "
            f"{len(self.buildings)} building(s)"
        ]
        for b in self.buildings:
            index = f"index v{b.index_version}" if b.index_version is not None else "not trained"
            lines.append(f"  {b.id}: {b.name!r}, {b.images} image(s), {index}")
        return "\n".join(lines)


def sqlite_file(database_url: str) -> Path:
    """The file behind a ``sqlite:///`` URL. ``InvalidInput`` for PostgreSQL or in-memory databases."""
    url = make_url(database_url)
    if not url.drivername.startswith("sqlite"):
        raise InvalidInput(f"{url.drivername} databases are not backed up by wayfinder; use pg_dump / pg_restore")
    if not url.database or url.database == ":memory:" or url.database.startswith("file:"):
        raise InvalidInput(f"{database_url!r} is not an SQLite file that can be backed up")
    return Path(url.database)


@contextmanager
def _open(path: Path, mode: str) -> Iterator[sqlite3.Connection]:
    # URI mode so a missing file is an error rather than a new empty database.
    connection = sqlite3.connect(f"{path.resolve().as_uri()}?mode={mode}", uri=True, timeout=30)
    try:
        yield connection
    finally:
        connection.close()


def _integrity(connection: sqlite3.Connection, label: str) -> None:
    try:
        rows = [row[0] for row in connection.execute("PRAGMA integrity_check").fetchall()]
    except sqlite3.DatabaseError as exc:
        raise InvalidInput(f"{label} is damaged: {exc}") from exc
    if rows != ["ok"]:
        raise InvalidInput(f"{label} failed the integrity check: {'; '.join(rows[:3])}")


def _summary(path: Path, connection: sqlite3.Connection, revision: str | None) -> DatabaseSummary:
    try:
        rows = connection.execute(
            "SELECT b.id, b.name, (SELECT count(*) FROM images i WHERE i.building_id = b.id), "
            "(SELECT x.version FROM indexes x WHERE x.id = b.serving_index_id) FROM buildings b ORDER BY b.id"
        ).fetchall()
    except sqlite3.DatabaseError as exc:
        raise InvalidInput(f"{path} does not hold Wayfinder's tables: {exc}") from exc
    return DatabaseSummary(
        path, path.stat().st_size, revision, [BuildingSummary(int(i), str(n), int(c), v) for i, n, c, v in rows]
    )


def _revision(path: Path) -> str | None:
    # A plain engine, not app.db's: its WAL pragma would rewrite the file being inspected.
    engine = create_engine(f"sqlite:///{path.resolve().as_uri()}?mode=ro&uri=true")
    try:
        return current_revision(engine)
    except SQLAlchemyError as exc:
        raise InvalidInput(f"{path} could not be read as a database: {getattr(exc, 'orig', None) or exc}") from exc
    except CommandError as exc:  # alembic's own: e.g. two rows in alembic_version
        raise InvalidInput(f"{path} has no single migration revision: {exc}") from exc
    finally:
        engine.dispose()


def inspect_database(path: Path, older: bool = False) -> DatabaseSummary:
    """Check that ``path`` is a sound Wayfinder database at the migration head (with
    ``older``: or at an older revision this version knows, whose tables are then
    checked by migrating it).

    Raises ``NotFound`` for a missing file and ``InvalidInput`` naming the problem:
    not SQLite, damaged, not Wayfinder's schema, or another migration.
    """
    if not path.is_file():
        raise NotFound(f"{path} does not exist or is not a file")
    with path.open("rb") as handle:
        header = handle.read(len(_SQLITE_MAGIC))
    if header != _SQLITE_MAGIC:
        raise InvalidInput(f"{path} is {'empty' if not header else 'not an SQLite database'}")
    with _open(path, "ro") as connection:
        _integrity(connection, str(path))
        tables = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "alembic_version" not in tables:
            raise InvalidInput(f"{path} is not a Wayfinder database (missing table(s): alembic_version)")
        revision, head = _revision(path), head_revision()
        if revision == head:
            missing = sorted(set(Base.metadata.tables) - tables)
            if missing:
                raise InvalidInput(f"{path} is not a Wayfinder database (missing table(s): {', '.join(missing)})")
        elif revision not in known_revisions():
            raise InvalidInput(
                f"{path} is at migration {revision!r}, which this version (head {head!r}) does not "
                "know; restore it with the Wayfinder version that wrote it"
            )
        elif not older:
            raise InvalidInput(
                f"{path} is at migration {revision!r}, older than this version's head {head!r}; "
                "wayfinder restore migrates it"
            )
        return _summary(path, connection, revision)


def _temporary_beside(target: Path) -> Path:
    return target.with_name(f".{target.name}.{uuid.uuid4().hex[:12]}.tmp")


def _copy(source: Path, source_mode: str, target: Path, migrate_from: str | None = None) -> None:
    """Copy ``source`` to ``target`` atomically with the backup API and an integrity check.
    ``migrate_from``: the copy is at that older revision; migrate it to the head and check
    it there before it replaces ``target`` (``InvalidInput`` if it cannot be migrated)."""
    temporary = _temporary_beside(target)
    try:
        with _open(source, source_mode) as src, closing(sqlite3.connect(temporary)) as dst:
            # pages=-1: one step, so the whole copy comes from one read snapshot.
            src.backup(dst, pages=-1)
            # The header copied from a WAL database says WAL; a backup must be one file.
            dst.execute("PRAGMA journal_mode=DELETE")
            _integrity(dst, f"the copy of {source}")
        if migrate_from is not None:
            try:
                migrate_to_head(f"sqlite:///{temporary}")
            except Exception as exc:
                raise InvalidInput(
                    f"{source} is at migration {migrate_from!r} and could not be migrated to {head_revision()!r}: {exc}"
                ) from exc
            # Migrating opened it as app.db does, in WAL mode; the copy must be one file again.
            with closing(sqlite3.connect(temporary)) as connection:
                connection.execute("PRAGMA journal_mode=DELETE")
            inspect_database(temporary)
        with temporary.open("rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(temporary, target)
        _fsync_folder(target.parent)
    finally:
        temporary.unlink(missing_ok=True)
        for suffix in ("-journal", "-wal", "-shm"):
            Path(f"{temporary}{suffix}").unlink(missing_ok=True)


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable (where the platform allows opening a folder)."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def _check_target(target: Path, live: Path) -> None:
    if target.is_dir():
        raise InvalidInput(f"{target} is a folder; give the file to write")
    if not target.parent.is_dir():
        raise InvalidInput(f"the folder {target.parent} does not exist")
    if target.exists() and live.exists() and os.path.samefile(target, live):
        raise InvalidInput(f"{target} is the live database itself")


def backup_database(database_url: str, target: Path) -> DatabaseSummary:
    """Copy the live database to ``target`` (replaced atomically); returns what the copy holds."""
    live = sqlite_file(database_url)
    if not live.is_file():
        raise NotFound(f"the database {live} does not exist")
    _check_target(target, live)
    _copy(live, "rw", target)
    with _open(target, "ro") as connection:
        return _summary(target, connection, _revision(target))


def processes_holding(path: Path) -> list[int]:
    """Pids of other processes that have ``path`` (or its -wal/-shm) open, from /proc
    (empty where /proc cannot be read)."""
    targets = {str(path.resolve()), f"{path.resolve()}-wal", f"{path.resolve()}-shm"}
    holders: list[int] = []
    try:
        entries = list(Path("/proc").iterdir())
    except OSError:
        return holders
    for entry in entries:
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if any(os.readlink(fd) in targets for fd in (entry / "fd").iterdir()):
                holders.append(int(entry.name))
        except OSError:
            continue
    return sorted(holders)


def restore_database(source: Path, database_url: str) -> DatabaseSummary:
    """Replace the database of ``database_url`` with the backup ``source`` (checked first).

    Raises ``Conflict`` while another process (a running server) has the database
    open: it would go on writing to the replaced file.
    """
    live = sqlite_file(database_url)
    revision = inspect_database(source, older=True).revision
    _check_target(live, source)
    holders = processes_holding(live) if live.exists() else []
    if holders:
        raise Conflict(
            f"{live} is open in process(es) {', '.join(map(str, holders))} (a running server?); "
            "stop it first, then restore"
        )
    _copy(source, "ro", live, migrate_from=None if revision == head_revision() else revision)
    # The replaced database's log must not be replayed onto the restored one.
    for suffix in ("-wal", "-shm", "-journal"):
        Path(f"{live}{suffix}").unlink(missing_ok=True)
    with _open(live, "ro") as connection:
        return _summary(live, connection, _revision(live))
