"""API servers that leave jobs to ``wayfinder worker`` processes on the same database:
the worker trains, the server serves the new version without a restart, and when a
worker is killed mid-job another one finishes it once the heartbeat has gone stale."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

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

JOB_ENV = {"WAYFINDER_RUN_JOBS": "false", "WAYFINDER_JOB_HEARTBEAT_S": "0.5", "WAYFINDER_JOB_STALE_S": "3",
           "WAYFINDER_INDEX_POLL_S": "0.5"}


def _worker(db: Path, log: Path) -> subprocess.Popen:
    with log.open("wb") as out:
        return subprocess.Popen([*wayfinder_command(), "worker"], env=server_env(db, **{**JOB_ENV,
                                "WAYFINDER_RUN_JOBS": "true"}), stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


def _kill(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)
    process.wait(20)


def test_a_killed_worker_s_job_is_finished_by_another_and_the_server_serves_it(servers: ServerPool,
                                                                                tmp_path: Path) -> None:
    db = tmp_path / "wayfinder.db"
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
            done, (tmp_path / "worker-2.log").read_text(errors="replace")[-2000:])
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
