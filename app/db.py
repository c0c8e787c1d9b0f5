"""Database plumbing: the engine factory, SQLite pragmas, sessions and migrations.

Transactions have exactly two owners:

- a request's session (``app.deps.get_session``) commits when the route returns and
  rolls back when it raises;
- a background job or CLI step uses ``session_scope`` below.

Services and repositories only ``flush()``. The schema comes only from the Alembic
migrations in the ``migrations`` package (``migrate_to_head``).

Because every unit of work ends in ``session_scope``, it is also the one place where
the database's own storage failures become domain errors (``storage_error``): a full
disk is ``StorageFull`` (507), a read-only, unopenable or failing database is
``StorageUnavailable`` (503). Either way the unit of work was rolled back, so the
message can say nothing was saved.
"""

from __future__ import annotations

import logging
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, cast

from sqlalchemy import CursorResult, Engine, Executable, Select, create_engine, event
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.errors import InvalidInput, StorageFull, StorageUnavailable

__all__ = [
    "create_engine_from_settings",
    "create_engine_from_url",
    "create_session_factory",
    "broken_reference",
    "session_scope",
    "storage_error",
    "unstorable_text",
    "read_large_binary",
    "rowcount",
    "migrate_to_head",
    "current_revision",
    "head_revision",
    "ON_COMMIT",
]

#: ``session.info`` key of a list of callables run after that session commits.
ON_COMMIT = "wayfinder.on_commit"

log = logging.getLogger(__name__)

_NOT_SAVED = "nothing of this change was saved"

# SQLite primary result codes (sqlite3.h); extended codes carry them in the low byte.
_SQLITE_BUSY, _SQLITE_LOCKED, _SQLITE_READONLY, _SQLITE_IOERR = 5, 6, 8, 10
_SQLITE_CORRUPT, _SQLITE_FULL, _SQLITE_CANTOPEN, _SQLITE_NOTADB = 11, 13, 14, 26

# PostgreSQL SQLSTATEs: disk_full, read_only_sql_transaction, cannot_connect_now, admin/crash shutdown.
_PG_FULL = {"53100"}
_PG_UNAVAILABLE = {"25006", "57P01", "57P02", "57P03"}


#: How long a SQLite writer waits in line for the write lock before its 503 (with Retry-After).
#: Writers hold it for well under a second (a replacement of the largest graph included), so
#: this is a queue of several, not one: at 5 s, six such replacements at once were five 503s.
SQLITE_BUSY_TIMEOUT_S = 15


def _sqlite_pragmas(dbapi_connection, connection_record) -> None:
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_S * 1000}")
        cursor.execute("PRAGMA synchronous=NORMAL")
    finally:
        cursor.close()


def create_engine_from_url(database_url: str) -> Engine:
    """An engine for ``database_url``; SQLite gets WAL, foreign keys and a busy timeout."""
    if database_url.startswith("sqlite"):
        engine = create_engine(
            database_url, connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_S}
        )
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(database_url, pool_pre_ping=True)


def create_engine_from_settings(settings: Settings) -> Engine:
    return create_engine_from_url(settings.database_url)


def create_session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(bind=engine, expire_on_commit=False, autoflush=True)


def run_on_commit(session: Session) -> None:
    """Run and clear the callbacks queued in ``session.info[ON_COMMIT]``."""
    for callback in session.info.pop(ON_COMMIT, []):
        callback()


def storage_error(exc: BaseException) -> StorageUnavailable | None:
    """The domain error for a database storage failure, or None for anything else.

    SQLite reports these as ``OperationalError`` with a result code; the code (not
    the English message) decides, with the message as a fallback for drivers that
    do not expose it. PostgreSQL is recognised by SQLSTATE. Constraint violations,
    SQL mistakes and everything else stay what they are.
    """
    orig = exc.orig if isinstance(exc, DBAPIError) else exc
    if isinstance(exc, DBAPIError) and exc.connection_invalidated:
        return StorageUnavailable(f"the database connection was lost ({orig}); {_NOT_SAVED}; retry")
    if isinstance(orig, sqlite3.Error):
        code = getattr(orig, "sqlite_errorcode", None)
        primary = code & 0xFF if isinstance(code, int) else None
        text = str(orig)
        lowered = text.lower()
        if primary == _SQLITE_FULL or "database or disk is full" in lowered:
            return StorageFull(f"the database's disk is full (SQLite: {text}); {_NOT_SAVED}; free disk space and retry")
        if primary == _SQLITE_READONLY or "readonly database" in lowered:
            return StorageUnavailable(f"the database is read-only (SQLite: {text}); {_NOT_SAVED}")
        if primary == _SQLITE_CANTOPEN or "unable to open" in lowered:
            return StorageUnavailable(f"the database file cannot be opened (SQLite: {text}); {_NOT_SAVED}")
        if primary == _SQLITE_IOERR or "disk i/o error" in lowered:
            return StorageUnavailable(f"the database's storage failed with an I/O error (SQLite: {text}); {_NOT_SAVED}")
        if primary in (_SQLITE_CORRUPT, _SQLITE_NOTADB) or "malformed" in lowered:
            return StorageUnavailable(f"the database file is damaged (SQLite: {text}); {_NOT_SAVED}")
        if primary in (_SQLITE_BUSY, _SQLITE_LOCKED) or "database is locked" in lowered:
            return StorageUnavailable(
                f"the database stayed locked by another writer (SQLite: {text}); {_NOT_SAVED}; retry"
            )
        return None
    sqlstate = getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)
    if sqlstate in _PG_FULL:
        return StorageFull(f"the database's disk is full ({orig}); {_NOT_SAVED}; free disk space and retry")
    if sqlstate in _PG_UNAVAILABLE or (isinstance(sqlstate, str) and sqlstate.startswith("08")):
        return StorageUnavailable(f"the database is unavailable ({orig}); {_NOT_SAVED}")
    return None


def unstorable_text(exc: BaseException) -> InvalidInput | None:
    """``InvalidInput`` for text PostgreSQL cannot store (a NUL character, which SQLite
    keeps), or None. psycopg refuses it before sending, as a ``DataError``; without this
    it would be a 500 on PostgreSQL for input that SQLite accepts."""
    orig = exc.orig if isinstance(exc, DBAPIError) else exc
    if type(orig).__name__ == "DataError" and "NUL (0x00)" in str(orig):
        return InvalidInput(f"text must not contain NUL (0x00) characters; {_NOT_SAVED}")
    return None


def broken_reference(exc: BaseException) -> bool:
    """Whether ``exc`` is a foreign-key violation: a row written for a parent (a building,
    a place) that another request deleted meanwhile. A unique violation, or anything
    else, is not. PostgreSQL says so by SQLSTATE 23503, SQLite only in its message."""
    orig = exc.orig if isinstance(exc, DBAPIError) else exc
    sqlstate = getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)
    if sqlstate is not None:
        return sqlstate == "23503"
    return "FOREIGN KEY constraint failed" in str(orig)


def rowcount(session: Session, statement: Executable) -> int:
    """Execute an UPDATE or DELETE ``statement`` in the session; the number of rows it matched."""
    # Session.execute is typed as returning Result; for these statements it is a CursorResult.
    return cast(CursorResult[Any], session.execute(statement)).rowcount


def read_large_binary(session: Session, statement: Select) -> bytes | None:
    """The one value of ``statement`` (a select of one binary column that finds at most
    one row), in the session's transaction; None when no row matches.

    On PostgreSQL the value is fetched in binary format: psycopg's default text format
    sends a bytea as hex, twice its size, and decodes it client-side. For a 61 MB index
    blob that measured 0.45 s against 0.15 s on loopback.
    """
    connection = session.connection()
    if connection.dialect.name != "postgresql":
        return session.execute(statement).scalar_one_or_none()
    compiled = statement.compile(dialect=connection.dialect)
    driver = connection.connection.driver_connection
    assert driver is not None  # None only once the connection is closed; session.connection() opened it
    with driver.cursor(binary=True) as cursor:
        cursor.execute(str(compiled), compiled.params)
        row = cursor.fetchone()
    return None if row is None else bytes(row[0])


@contextmanager
def session_scope(session_factory: sessionmaker[Session]) -> Iterator[Session]:
    """A unit of work outside a request: commit on success, roll back on error.

    A storage failure (see ``storage_error``) is re-raised as ``StorageFull`` or
    ``StorageUnavailable``, chained to the driver's error.
    """
    session = session_factory()
    try:
        yield session
        session.commit()
    except BaseException as exc:
        try:
            session.rollback()
        except Exception:  # a broken connection may refuse even the rollback; the first error is the one to report
            log.warning("rollback failed after %r", exc, exc_info=True)
        storage = storage_error(exc)
        if storage is not None:
            raise storage from exc
        invalid = unstorable_text(exc)
        if invalid is not None:
            raise invalid from exc
        raise
    finally:
        session.close()
    run_on_commit(session)


def _alembic_config(database_url: str):
    from alembic.config import Config

    import migrations

    folder = Path(migrations.__file__).parent
    config = Config(str(folder / "alembic.ini"))
    config.set_main_option("script_location", str(folder))
    # env.py reads the URL from this attribute, never from alembic.ini.
    config.attributes["database_url"] = database_url
    return config


def migrate_to_head(database_url: str) -> None:
    """Upgrade the database at ``database_url`` to the newest migration."""
    from alembic import command

    command.upgrade(_alembic_config(database_url), "head")


def _scripts():
    """This version's migration scripts."""
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(_alembic_config("sqlite://"))


def known_revisions() -> set[str]:
    """Every migration revision this version of the code knows (older ones and the head)."""
    return {script.revision for script in _scripts().walk_revisions()}


def head_revision() -> str | None:
    return _scripts().get_current_head()


def current_revision(engine: Engine) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()
