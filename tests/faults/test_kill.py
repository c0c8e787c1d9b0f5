"""SIGKILL of the real server in the middle of work, then a restart on the same file.

Nothing in the process gets a chance to clean up: no lifespan exit, no rollback, no
SQLite close. What must hold afterwards comes from the design alone: each unit of
work is one transaction (WAL makes it atomic on disk), the trained index is stored
and pointed at in one commit, and ``JobRunner.recover`` fails jobs a dead process
left running.
"""

from __future__ import annotations

import csv
import subprocess
import threading
import time
from pathlib import Path

import httpx

from app.services.images import sha256_hex
from tests.conftest import ADMIN_TOKEN, graph_for
from tests.faults.server import (
    ServerPool,
    cpu_seconds,
    image_hashes,
    integrity,
    localize_answers,
    make_building,
    query_images,
    scalar,
    server_env,
    train,
    wait_for_job,
    wait_until_working,
    wayfinder_command,
)
from tests.utils import scenes


def test_kill_during_training_keeps_the_old_index_and_fails_the_job(servers: ServerPool, tmp_path: Path) -> None:
    db = tmp_path / "wayfinder.db"
    server = servers.start(db)
    building = make_building(server.http, "Killed Tower", n_places=4, views=3)
    first = wait_for_job(server.http, train(server.http, building.id))
    assert first["state"] == "succeeded", first
    queries = query_images(building)
    before = localize_answers(server.http, building.id, queries)
    assert [a[0] for a in before].count("localized") >= 3, before  # a meaningful baseline, not all not_found
    assert all(a[1] == tag for a, tag in zip(before, building.tags, strict=True) if a[0] == "localized"), before
    assert {a[3] for a in before} == {1}

    job_id = train(server.http, building.id, vocabulary_size=80)
    # Kill once the job is doing real work (features loaded, k-means or calibration under way).
    wait_until_working(server.http, job_id)
    server.kill()

    server = servers.restart(server)
    assert integrity(db) == "ok"
    job = server.http.get(f"/v1/jobs/{job_id}").json()
    assert job["state"] == "failed", job
    assert "interrupted" in job["error"] and "interrupted" in job["message"], job
    assert job["finished_at"] is not None and job["result"] is None
    # Nothing of the killed training was stored: still one vocabulary and one index version.
    assert scalar(db, "SELECT count(*) FROM indexes WHERE building_id = ?", building.id) == 1
    assert scalar(db, "SELECT count(*) FROM vocabularies WHERE building_id = ?", building.id) == 1
    index = server.http.get(f"/v1/buildings/{building.id}").json()["index"]
    assert index["state"] == "ready" and index["version"] == 1, index
    assert localize_answers(server.http, building.id, queries) == before

    again = wait_for_job(server.http, train(server.http, building.id))
    assert again["state"] == "succeeded" and again["result"]["version"] == 2, again
    after = localize_answers(server.http, building.id, queries)
    assert {a[3] for a in after} == {2}
    # Version 2 answers, and answers right: the query views are of building.tags in order.
    assert [a[0] for a in after].count("localized") >= 3, after
    assert all(a[1] == tag for a, tag in zip(after, building.tags, strict=True) if a[0] == "localized"), after


def _write_dataset(folder: Path, tag: str, n: int) -> tuple[Path, list[Path]]:
    """``n`` JPEG views of one place and a manifest (path, tag, walk, frame) for them."""
    (folder / "images").mkdir(parents=True)
    texture = scenes.place_texture(7)
    paths = []
    for i, image in enumerate(scenes.sequence(texture, 300, n)):
        path = folder / "images" / f"frame_{i + 1:03d}.jpg"
        path.write_bytes(scenes.encode_jpeg(image))
        paths.append(path)
    manifest = folder / "manifest.csv"
    with manifest.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "tag", "walk", "frame"])
        for i, path in enumerate(paths):
            writer.writerow([f"images/{path.name}", tag, "walk-1", i + 1])
    return manifest, paths


def test_kill_during_a_multi_file_upload_stores_all_or_nothing(servers: ServerPool, tmp_path: Path) -> None:
    db = tmp_path / "wayfinder.db"
    n_files, n_first = 24, 4
    manifest, paths = _write_dataset(tmp_path / "data", "hall", n_files)
    server = servers.start(db)
    building_id = server.http.post("/v1/buildings", json={"name": "Upload Tower"}).json()["id"]
    assert server.http.put(f"/v1/buildings/{building_id}/graph", json=graph_for(["hall", "lift"])).status_code == 200

    def files(chosen: list[Path]) -> list[tuple]:
        return [("files", (p.name, p.read_bytes(), "image/jpeg")) for p in chosen]

    # An earlier request that completed: the re-run must count these as already there.
    response = server.http.post(
        f"/v1/buildings/{building_id}/images",
        files=files(paths[:n_first]),
        data={"tag": "hall", "walk": "walk-1", "order": "1"},
    )
    assert response.status_code == 201, response.text

    # The big request: every file is decoded and analysed before the one commit, so the
    # server is busy with it for seconds. Kill once it has spent CPU time on it.
    big = paths[n_first:]
    outcome: dict[str, object] = {}

    def send() -> None:
        try:
            outcome["response"] = httpx.post(
                f"{server.url}/v1/buildings/{building_id}/images",
                files=files(big),
                data={"tag": "hall", "walk": "walk-1", "order": str(n_first + 1)},
                headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
                timeout=60,
            )
        except httpx.HTTPError as exc:
            outcome["error"] = exc

    idle = cpu_seconds(server.process.pid)
    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    deadline = time.monotonic() + 30
    while cpu_seconds(server.process.pid) - idle < 0.6 and sender.is_alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert sender.is_alive(), f"the upload finished before the kill: {outcome}"
    server.kill()
    sender.join(30)
    assert "error" in outcome, f"the killed server still answered: {outcome}"

    server = servers.restart(server)
    assert integrity(db) == "ok"
    stored = image_hashes(server.http, building_id)
    request_hashes = {sha256_hex(p.read_bytes()) for p in big}
    of_request = request_hashes & set(stored)
    assert len(of_request) in (0, len(request_hashes)), f"{len(of_request)} of {len(request_hashes)} files stored"
    assert len(stored) == len(set(stored)) == n_first + len(of_request)

    # The re-run of the same import completes the set, without duplicates.
    result = subprocess.run(
        [*wayfinder_command(), "import", "Upload Tower", str(manifest), "--url", server.url, "--batch", "16"],
        env=server_env(db),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    already = n_first + len(of_request)
    assert f"{n_files - already} stored, {already} already there, 0 failed" in result.stderr, result.stderr[-2000:]
    stored = image_hashes(server.http, building_id)
    assert len(stored) == len(set(stored)) == n_files
    assert set(stored) == {sha256_hex(p.read_bytes()) for p in paths}
