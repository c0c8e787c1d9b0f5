"""``session_scope`` turns SQLite's own storage errors into the domain's, on any machine.

No mount needed: SQLite raises the same result codes for a database opened
read-only (SQLITE_READONLY) and for one that reached its page quota
(``PRAGMA max_page_count``: SQLITE_FULL, "database or disk is full") as it does for
a read-only or full disk. The quota is set by the test on its own engine's
connections; the service has no such setting.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import event, func, select
from sqlalchemy.exc import IntegrityError

from app.db import create_engine_from_url, create_session_factory, migrate_to_head, session_scope
from app.errors import StorageFull, StorageUnavailable
from app.models import AuditLog, Building
from app.services import buildings


@pytest.fixture
def db_url(tmp_path: Path) -> str:
    url = f"sqlite:///{tmp_path / 'wayfinder.db'}"
    migrate_to_head(url)
    return url


def _count(url: str) -> int:
    engine = create_engine_from_url(url)
    try:
        with create_session_factory(engine)() as session:
            return int(session.scalar(select(func.count(Building.id))) or 0)
    finally:
        engine.dispose()


def test_a_full_database_is_storage_full_and_rolls_back(db_url: str) -> None:
    engine = create_engine_from_url(db_url)

    @event.listens_for(engine, "connect")
    def quota(dbapi_connection, _record) -> None:
        pages = dbapi_connection.execute("PRAGMA page_count").fetchone()[0]
        dbapi_connection.execute(f"PRAGMA max_page_count = {pages + 2}")

    factory = create_session_factory(engine)
    try:
        with pytest.raises(StorageFull) as raised, session_scope(factory) as session:
            buildings.create_building(session, "Quota Tower")
            session.add_all(
                AuditLog(route="/x" * 140, method="POST", actor="admin", outcome_status=201) for _ in range(500)
            )
    finally:
        engine.dispose()
    assert raised.value.status_code == 507 and "full" in raised.value.detail and "saved" in raised.value.detail
    assert _count(db_url) == 0  # the building of the same unit of work was rolled back too


def test_a_read_only_database_is_storage_unavailable_and_reads_work(db_url: str) -> None:
    writer = create_engine_from_url(db_url)
    with session_scope(create_session_factory(writer)) as session:
        buildings.create_building(session, "Existing Tower")
    writer.dispose()
    path = db_url.removeprefix("sqlite:///")
    engine = create_engine_from_url(f"sqlite:///file:{path}?mode=ro&uri=true")
    factory = create_session_factory(engine)
    try:
        with session_scope(factory) as session:
            assert [b.name for b in buildings.list_buildings(session)] == ["Existing Tower"]
        with pytest.raises(StorageUnavailable) as raised, session_scope(factory) as session:
            buildings.create_building(session, "New Tower")
    finally:
        engine.dispose()
    assert type(raised.value) is StorageUnavailable and raised.value.status_code == 503
    assert "read-only" in raised.value.detail
    assert _count(db_url) == 1


def test_other_database_errors_are_left_alone(db_url: str) -> None:
    engine = create_engine_from_url(db_url)
    factory = create_session_factory(engine)
    with session_scope(factory) as session:
        buildings.create_building(session, "Same Name")
    # A constraint violation is the callers' business (services turn it into a 409), never a storage error.
    with pytest.raises(IntegrityError), session_scope(factory) as session:
        session.add(Building(name="Same Name"))
        session.flush()
    engine.dispose()
