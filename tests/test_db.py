"""db: reading large binary values (binary transfer on PostgreSQL, plain on SQLite)."""

from __future__ import annotations

import numpy as np
from sqlalchemy import select

from app.db import create_engine_from_url, create_session_factory, migrate_to_head, read_large_binary
from app.models import Building, MapIndexRecord, Vocabulary


def test_read_large_binary_gives_the_stored_bytes_or_none(database_url):
    migrate_to_head(database_url)
    engine = create_engine_from_url(database_url)
    session_factory = create_session_factory(engine)
    # Every byte value, NULs and a hex-looking prefix included, and a few MB of it.
    payload = b"\\x00ff" + bytes(range(256)) * 8192 + np.random.default_rng(0).bytes(3_000_000)
    with session_factory() as session:
        building = Building(name="Blob Tower")
        session.add(building)
        session.flush()
        vocabulary = Vocabulary(building_id=building.id, size=1, config={}, centroids=b"\0" * 512, n_descriptors=0)
        session.add(vocabulary)
        session.flush()
        record = MapIndexRecord(
            building_id=building.id, version=1, vocabulary_id=vocabulary.id, blob=payload, config={}, n_images=0
        )
        session.add(record)
        session.commit()
        record_id = record.id
    with session_factory() as session:
        blob = read_large_binary(session, select(MapIndexRecord.blob).where(MapIndexRecord.id == record_id))
        assert type(blob) is bytes and blob == payload
        assert read_large_binary(session, select(MapIndexRecord.blob).where(MapIndexRecord.id == record_id + 1)) is None
        # It reads inside the session's own transaction: an uncommitted change is seen.
        session.get(MapIndexRecord, record_id).blob = b"changed"
        session.flush()
        assert (
            read_large_binary(session, select(MapIndexRecord.blob).where(MapIndexRecord.id == record_id)) == b"changed"
        )
        session.rollback()
    engine.dispose()


def test_broken_reference_tells_a_foreign_key_from_a_unique_violation(tmp_path):
    import sqlite3

    from sqlalchemy.exc import IntegrityError

    from app.db import broken_reference

    connection = sqlite3.connect(tmp_path / "fk.db")
    connection.execute("PRAGMA foreign_keys=ON")
    connection.execute("CREATE TABLE parent (id INTEGER PRIMARY KEY)")
    connection.execute(
        "CREATE TABLE child (id INTEGER PRIMARY KEY, parent_id INTEGER REFERENCES parent(id), name TEXT UNIQUE)"
    )
    connection.execute("INSERT INTO parent VALUES (1)")
    connection.execute("INSERT INTO child VALUES (1, 1, 'a')")
    caught = {}
    for kind, sql in (
        ("foreign", "INSERT INTO child VALUES (2, 99, 'b')"),
        ("unique", "INSERT INTO child VALUES (3, 1, 'a')"),
    ):
        try:
            connection.execute(sql)
        except sqlite3.IntegrityError as exc:
            caught[kind] = IntegrityError(sql, {}, exc)
    connection.close()
    assert broken_reference(caught["foreign"]) is True
    assert broken_reference(caught["unique"]) is False
