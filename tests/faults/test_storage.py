"""A full disk and a read-only database, for real: the SQLite file lives on a small tmpfs.

Disk full: the tmpfs is filled to ENOSPC while the server runs, so SQLite itself
answers SQLITE_FULL. Read-only: Linux refuses to remount a file system read-only
while a process has a file on it open for writing, so the server is killed (as a
crash would; that leaves the ``-wal``/``-shm`` files SQLite needs to read a WAL
database from read-only storage), the tmpfs is remounted ``ro``, and a new server
starts on it. Both variants skip where mounting is not permitted.
"""

from __future__ import annotations

from tests.faults.server import (
    Building,
    Server,
    ServerPool,
    Tmpfs,
    checkpoint,
    image_hashes,
    integrity,
    localize_answers,
    make_building,
    query_images,
    scalar,
    train,
    wait_for_job,
    wait_for_state,
)
from tests.utils import scenes


def _trained(server: Server, name: str, n_places: int = 3, views: int = 2) -> tuple[Building, list[bytes], list]:
    building = make_building(server.http, name, n_places=n_places, views=views)
    job = wait_for_job(server.http, train(server.http, building.id))
    assert job["state"] == "succeeded", job
    queries = query_images(building)
    answers = localize_answers(server.http, building.id, queries)
    assert [a[0] for a in answers].count("localized") >= 2, answers
    return building, queries, answers


def _new_files(building: Building, seed: int, n: int = 4) -> list[tuple]:
    texture = building.textures[building.tags[0]]
    return [
        ("files", (f"new-{i}.jpg", scenes.encode_jpeg(image), "image/jpeg"))
        for i, image in enumerate(scenes.sequence(texture, seed, n))
    ]


def _still_serving(server: Server, building: Building, queries: list[bytes], answers: list) -> None:
    assert server.http.get("/health").status_code == 200
    body = server.http.get(f"/v1/buildings/{building.id}")
    assert body.status_code == 200, body.text
    assert body.json()["index"]["state"] == "ready" and body.json()["index"]["version"] == 1, body.text
    assert localize_answers(server.http, building.id, queries) == answers


def test_disk_full_during_an_upload_is_507_stores_nothing_and_reads_keep_working(
    servers: ServerPool, tmpfs: Tmpfs
) -> None:
    db = tmpfs.path / "wayfinder.db"
    server = servers.start(db)
    building, queries, answers = _trained(server, "Full Tower")
    hashes = image_hashes(server.http, building.id)
    files = _new_files(building, seed=777)

    assert tmpfs.fill() > 0
    response = server.http.post(f"/v1/buildings/{building.id}/images", files=files, data={"tag": building.tags[0]})
    assert response.status_code == 507, response.text
    body = response.json()
    assert body["error"] == "storage_full" and "full" in body["detail"] and "saved" in body["detail"], body
    assert image_hashes(server.http, building.id) == hashes  # no partial rows
    _still_serving(server, building, queries, answers)

    # Space comes back: the same request now succeeds, without a restart.
    tmpfs.free()
    response = server.http.post(f"/v1/buildings/{building.id}/images", files=files, data={"tag": building.tags[0]})
    assert response.status_code == 201, response.text
    assert [image["duplicate"] for image in response.json()["images"]] == [False] * len(files)
    assert len(image_hashes(server.http, building.id)) == len(hashes) + len(files)
    assert integrity(db) == "ok"


def test_disk_full_during_training_fails_the_job_and_the_old_index_serves(servers: ServerPool, tmpfs: Tmpfs) -> None:
    db = tmpfs.path / "wayfinder.db"
    server = servers.start(db)
    building, queries, answers = _trained(server, "Full Training Tower", n_places=3, views=3)

    # The disk keeps a little room, as disks that fill up usually do: enough for the job's
    # own small rows, not for the new index (2000 words are 1 MiB of centroids alone).
    checkpoint(db)
    job_id = train(server.http, building.id, vocabulary_size=2000)
    job = wait_for_state(server.http, job_id, {"running", "succeeded", "failed"})
    assert job["state"] == "running", f"the disk would fill too late: {job}"
    tmpfs.fill(leave=512 * 1024)
    job = wait_for_job(server.http, job_id, timeout_s=60)
    assert job["state"] == "failed", job
    assert "disk is full" in job["error"] and "saved" in job["error"], job
    assert scalar(db, "SELECT count(*) FROM indexes WHERE building_id = ?", building.id) == 1
    _still_serving(server, building, queries, answers)

    tmpfs.free()
    job = wait_for_job(server.http, train(server.http, building.id))
    assert job["state"] == "succeeded" and job["result"]["version"] == 2, job
    assert {a[3] for a in localize_answers(server.http, building.id, queries)} == {2}
    assert integrity(db) == "ok"


def test_read_only_database_is_503_stores_nothing_and_reads_keep_working(servers: ServerPool, tmpfs: Tmpfs) -> None:
    db = tmpfs.path / "wayfinder.db"
    server = servers.start(db)
    building, queries, answers = _trained(server, "Read-only Tower")
    hashes = image_hashes(server.http, building.id)
    server.kill()
    tmpfs.remount("ro")

    server = servers.start(db)
    _still_serving(server, building, queries, answers)
    response = server.http.post(
        f"/v1/buildings/{building.id}/images", files=_new_files(building, seed=888), data={"tag": building.tags[0]}
    )
    assert response.status_code == 503, response.text
    body = response.json()
    assert body["error"] == "storage_unavailable" and "read-only" in body["detail"], body
    response = server.http.post(f"/v1/buildings/{building.id}/train", json={"vocabulary_size": 50})
    assert response.status_code == 503 and "read-only" in response.json()["detail"], response.text
    response = server.http.post("/v1/buildings", json={"name": "Another"})
    assert response.status_code == 503, response.text
    assert image_hashes(server.http, building.id) == hashes
    assert [b["id"] for b in server.http.get("/v1/buildings").json()["buildings"]] == [building.id]
    assert integrity(db) == "ok"
