"""A stored index that is damaged or missing when the server starts.

One database with two trained buildings is made through the real server and
stopped cleanly (so it is one self-contained file); each case copies it, damages
building A's stored index behind the server's back with plain sqlite3 (as a bad
disk, a botched restore or a hand-edit would), and starts a server on the copy.
A must report why it cannot serve and refuse localize with 409; B must serve
exactly as before; /health must stay up; retraining A must repair it.
"""

from __future__ import annotations

import shutil
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.faults.server import (
    Building,
    ServerPool,
    integrity,
    localize_answers,
    make_building,
    query_images,
    train,
    wait_for_job,
)


@dataclass(frozen=True)
class TwoBuildings:
    db: Path
    damaged: Building
    healthy: Building
    damaged_queries: list[bytes]
    healthy_queries: list[bytes]
    healthy_answers: list[tuple]


@pytest.fixture(scope="module")
def two_buildings(tmp_path_factory: pytest.TempPathFactory) -> TwoBuildings:
    workdir = tmp_path_factory.mktemp("two-buildings")
    pool = ServerPool(workdir)
    try:
        server = pool.start(workdir / "wayfinder.db")
        damaged = make_building(server.http, "Tower A", seed=100)
        healthy = make_building(server.http, "Tower B", seed=200)
        for building in (damaged, healthy):
            job = wait_for_job(server.http, train(server.http, building.id))
            assert job["state"] == "succeeded", job
        healthy_queries = query_images(healthy)
        healthy_answers = localize_answers(server.http, healthy.id, healthy_queries)
        assert [a[0] for a in healthy_answers].count("localized") >= 2, healthy_answers
        server.stop()  # clean: the last connection checkpoints the WAL into the file, which can be copied
        # (uvicorn re-raises the SIGTERM it handled, so the exit status is -15 after a clean shutdown)
        assert "Application shutdown complete" in server.log(), server.log()
        wal = workdir / "wayfinder.db-wal"
        assert not wal.exists() or wal.stat().st_size == 0
    finally:
        pool.close()
    return TwoBuildings(
        workdir / "wayfinder.db", damaged, healthy, query_images(damaged), healthy_queries, healthy_answers
    )


def _garbage_blob(connection: sqlite3.Connection, index_id: int) -> None:
    connection.execute("UPDATE indexes SET blob = randomblob(4096) WHERE id = ?", (index_id,))


def _empty_blob(connection: sqlite3.Connection, index_id: int) -> None:
    connection.execute("UPDATE indexes SET blob = x'' WHERE id = ?", (index_id,))


def _missing_vocabulary(connection: sqlite3.Connection, index_id: int) -> None:
    # foreign_keys is off on a plain connection, as it is for any tool outside the service.
    connection.execute(
        "DELETE FROM vocabularies WHERE id = (SELECT vocabulary_id FROM indexes WHERE id = ?)", (index_id,)
    )


def _missing_index_row(connection: sqlite3.Connection, index_id: int) -> None:
    connection.execute("DELETE FROM indexes WHERE id = ?", (index_id,))


@pytest.mark.parametrize(
    "damage, reason",
    [
        (_garbage_blob, "unreadable"),
        (_missing_vocabulary, "vocabulary"),
        (_missing_index_row, "does not exist"),
    ],
    ids=["garbage-blob", "missing-vocabulary", "missing-index-row"],
)
def test_a_damaged_index_marks_only_its_building_unavailable(
    two_buildings: TwoBuildings,
    servers: ServerPool,
    tmp_path: Path,
    damage: Callable[[sqlite3.Connection, int], None],
    reason: str,
) -> None:
    db = tmp_path / "wayfinder.db"
    shutil.copyfile(two_buildings.db, db)
    damaged, healthy = two_buildings.damaged, two_buildings.healthy
    connection = sqlite3.connect(db)
    try:
        (index_id,) = connection.execute(
            "SELECT serving_index_id FROM buildings WHERE id = ?", (damaged.id,)
        ).fetchone()
        damage(connection, index_id)
        connection.commit()
    finally:
        connection.close()
    assert integrity(db) == "ok"  # the file is sound; what it holds is not

    server = servers.start(db)
    health = server.http.get("/health")
    assert health.status_code == 200
    assert health.json() == {"status": "degraded", "unavailable_buildings": [damaged.id]}
    index = server.http.get(f"/v1/buildings/{damaged.id}").json()["index"]
    assert index["state"] == "unavailable", index
    assert str(index_id) in index["reason"] and reason in index["reason"], index
    listed = {b["id"]: b["index"]["state"] for b in server.http.get("/v1/buildings").json()["buildings"]}
    assert listed == {damaged.id: "unavailable", healthy.id: "ready"}

    response = server.http.post(
        f"/v1/buildings/{damaged.id}/localize",
        files={"image": ("q.jpg", two_buildings.damaged_queries[0], "image/jpeg")},
    )
    assert response.status_code == 409, response.text
    body = response.json()
    assert body["error"] == "index_unavailable" and reason in body["detail"], body
    assert localize_answers(server.http, healthy.id, two_buildings.healthy_queries) == two_buildings.healthy_answers

    # Retraining is the repair: a new version serves, without a restart.
    job = wait_for_job(server.http, train(server.http, damaged.id))
    assert job["state"] == "succeeded", job
    assert server.http.get(f"/v1/buildings/{damaged.id}").json()["index"]["state"] == "ready"
    answers = localize_answers(server.http, damaged.id, two_buildings.damaged_queries)
    assert [a[0] for a in answers].count("localized") >= 2, answers
    assert all(a[1] == tag for a, tag in zip(answers, damaged.tags, strict=True) if a[0] == "localized"), answers
    assert server.http.get("/health").json() == {"status": "ok", "unavailable_buildings": []}
