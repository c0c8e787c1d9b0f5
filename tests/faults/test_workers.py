"""API servers that leave jobs to ``wayfinder worker`` processes on the same database:
the worker trains, the server serves the new version without a restart, and when a
worker is killed mid-job another one finishes it once the heartbeat has gone stale.

On the ``database_url`` fixture's database: a SQLite file, or with
WAYFINDER_TEST_DATABASE_URL a PostgreSQL database of its own (the deployment shape
this exists for)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from sqlalchemy import text

from app.db import create_engine_from_url
from tests.conftest import ON_POSTGRES
from tests.faults.server import (
    ServerPool,
    localize_answers,
    make_building,
    query_images,
    server_env,
    train,
    wait_for_job,
    wait_until_working,
    wayfinder_command,
)

JOB_ENV = {
    "WAYFINDER_RUN_JOBS": "false",
    "WAYFINDER_JOB_HEARTBEAT_S": "0.5",
    "WAYFINDER_JOB_STALE_S": "3",
    "WAYFINDER_INDEX_POLL_S": "0.5",
}


def _worker(db: str, log: Path) -> subprocess.Popen:
    with log.open("wb") as out:
        return subprocess.Popen(
            [*wayfinder_command(), "worker"],
            env=server_env(db, **{**JOB_ENV, "WAYFINDER_RUN_JOBS": "true"}),
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )


def _kill(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)
    process.wait(20)


def test_a_killed_worker_s_job_is_finished_by_another_and_the_server_serves_it(
    servers: ServerPool, tmp_path: Path, database_url: str
) -> None:
    db = database_url
    server = servers.start(db, **JOB_ENV)
    building = make_building(server.http, "Worked Tower", n_places=4, views=3)
    first = _worker(db, tmp_path / "worker-1.log")
    second = None
    try:
        job_id = train(server.http, building.id, vocabulary_size=80)
        wait_until_working(server.http, job_id)
        _kill(first)
        # The server runs no jobs itself: the job stays "running" until its heartbeat goes stale.
        time.sleep(1.0)
        assert server.http.get(f"/v1/jobs/{job_id}").json()["state"] == "running"
        second = _worker(db, tmp_path / "worker-2.log")
        done = wait_for_job(server.http, job_id, timeout_s=120)
        assert done["state"] == "succeeded" and done["result"]["version"] == 1, (
            done,
            (tmp_path / "worker-2.log").read_text(errors="replace")[-2000:],
        )
        # The server picks the new index up from the database within its poll interval.
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            answers = localize_answers(server.http, building.id, query_images(building))
            if {a[3] for a in answers} == {1}:
                break
            time.sleep(0.2)
        assert {a[3] for a in answers} == {1}, answers
        assert [a[0] for a in answers].count("localized") >= 3, answers
        assert all(a[1] == tag for a, tag in zip(answers, building.tags, strict=True) if a[0] == "localized")
    finally:
        _kill(first)
        if second is not None:
            _kill(second)


@pytest.mark.skipif(
    not ON_POSTGRES, reason="PostgreSQL only: on SQLite a restarted server fails the job instead (test_kill.py)"
)
def test_a_server_killed_mid_training_on_postgresql_leaves_its_job_to_another_replica(
    servers: ServerPool, database_url: str
) -> None:
    """The server runs jobs itself (WAYFINDER_RUN_JOBS=true, the default) and is killed
    mid-training. Another replica on the same database serves the old version unchanged,
    re-queues the job once its heartbeat is stale and finishes it; nothing of the killed
    run was stored."""
    env = {k: v for k, v in JOB_ENV.items() if k != "WAYFINDER_RUN_JOBS"}
    first = servers.start(database_url, **env)
    building = make_building(first.http, "Replica Tower", n_places=4, views=3)
    assert wait_for_job(first.http, train(first.http, building.id))["state"] == "succeeded"
    queries = query_images(building)
    before = localize_answers(first.http, building.id, queries)
    assert {a[3] for a in before} == {1} and [a[0] for a in before].count("localized") >= 3, before

    job_id = train(first.http, building.id, vocabulary_size=80)
    wait_until_working(first.http, job_id)
    first.kill()
    second = servers.start(database_url, **env)
    assert localize_answers(second.http, building.id, queries) == before
    done = wait_for_job(second.http, job_id, timeout_s=120)
    assert done["state"] == "succeeded" and done["result"]["version"] == 2, done
    engine = create_engine_from_url(database_url)
    try:
        with engine.connect() as connection:
            for table in ("indexes", "vocabularies"):
                count = connection.execute(
                    text(f"SELECT count(*) FROM {table} WHERE building_id = :b"), {"b": building.id}
                ).scalar_one()
                assert count == 2, (table, count)
    finally:
        engine.dispose()
    after = localize_answers(second.http, building.id, queries)
    assert {a[3] for a in after} == {2}, after
    assert all(a[1] == tag for a, tag in zip(after, building.tags, strict=True) if a[0] == "localized"), after
