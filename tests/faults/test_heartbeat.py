"""A job's heartbeat that the database refused (its write lock held past the busy timeout)
is tried again within a second, not a whole interval later: during a training under graph
uploads the beats went unrecorded, and a job that beats too seldom is taken for dead."""

from __future__ import annotations

import sqlite3
import time
from datetime import timedelta
from pathlib import Path

import pytest

from app.db import create_engine_from_url, create_session_factory, migrate_to_head, session_scope
from app.models import Job, utcnow
from app.services import jobs
from app.services.buildings import create_building

pytestmark = pytest.mark.sqlite_only("another sqlite3 connection holds the write lock")


def test_a_refused_heartbeat_is_recorded_soon_after_the_lock_is_released(tmp_path: Path) -> None:
    path = tmp_path / "wayfinder.db"
    url = f"sqlite:///{path}"
    migrate_to_head(url)
    engine = create_engine_from_url(url)
    factory = create_session_factory(engine)
    started = utcnow() - timedelta(minutes=1)
    with session_scope(factory) as session:
        building = create_building(session, "Beating")
        job = Job(building_id=building.id, kind="train", state="running", started_at=started, heartbeat_at=started)
        session.add(job)
        session.flush()
        job_id = job.id
    with engine.connect() as connection:
        busy_s = connection.exec_driver_sql("PRAGMA busy_timeout").scalar() / 1000
    every_s = 6.0
    locker = sqlite3.connect(path, isolation_level=None)
    try:
        with jobs.heartbeat(factory, job_id, started, every_s):
            time.sleep(every_s - 0.5)
            locker.execute("BEGIN IMMEDIATE")  # the first beat waits behind it, and gives up
            time.sleep(busy_s + 1.0)
            locker.execute("COMMIT")
            released = utcnow()
            time.sleep(2.0)  # well within the interval: only a retry can have beaten meanwhile
            with factory() as session:
                beat = session.get(Job, job_id).heartbeat_at
    finally:
        locker.close()
        engine.dispose()
    assert beat is not None and beat >= released, (beat, released)
