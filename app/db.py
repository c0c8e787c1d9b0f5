"""Database plumbing: the engine factory, SQLite pragmas, sessions and migrations.

Transactions have exactly two owners:

- a request's session (``app.deps.get_session``) commits when the route returns and
  rolls back when it raises;
- a background job or CLI step uses ``session_scope`` below.

Services and repositories only ``flush()``. The schema comes only from the Alembic
migrations in the ``migrations`` package (``migrate_to_head``).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings

__all__ = [
    "create_engine_from_settings",
    "create_engine_from_url",
    "create_session_factory",
    "session_scope",
    "migrate_to_head",
    "current_revision",
    "head_revision",
    "ON_COMMIT",
]

#: ``session.info`` key of a list of callables run after that session commits.
ON_COMMIT = "wayfinder.on_commit"


def _sqlite_pragmas(dbapi_connection, connection_record) -> None:
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA busy_timeout=5000")
        cursor.execute("PRAGMA synchronous=NORMAL")
    finally:
        cursor.close()


def create_engine_from_url(database_url: str) -> Engine:
    """An engine for ``database_url``; SQLite gets WAL, foreign keys and a busy timeout."""
    if database_url.startswith("sqlite"):
        engine = create_engine(database_url, connect_args={"check_same_thread": False, "timeout": 5})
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


@contextmanager
def session_scope(session_factory: sessionmaker[Session]) -> Iterator[Session]:
    """A unit of work outside a request: commit on success, roll back on error."""
    session = session_factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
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


def head_revision() -> str | None:
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(_alembic_config("sqlite://")).get_current_head()


def current_revision(engine: Engine) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()
