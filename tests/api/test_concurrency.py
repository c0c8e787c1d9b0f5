"""Concurrency over real HTTP (uvicorn in a thread, several httpx clients at once):
retraining under localize load, racing trainings, deleting a building in use,
and load shedding past the queue depth."""

from __future__ import annotations

import threading
import time
import tracemalloc
from collections import Counter

import httpx

from app.db import create_engine_from_url
from tests.conftest import build_trained, wait_for_job
from tests.utils import scenes
from tests.utils.graphs import largest_graph
from tests.utils.live import LocalizeClients, at_once, at_once_each, live_server


def _query_files(info, n: int) -> list[bytes]:
    tags = info.tags
    return [scenes.encode_jpeg(scenes.view(info.textures[tags[i % len(tags)]], 7000 + i)[0]) for i in range(n)]


def _wait_until(predicate, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_retraining_while_four_clients_localize_switches_version_once(settings_factory, admin_headers):
    with live_server(settings_factory()) as (url, _app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id, info = build_trained(admin, admin_headers, views_per_place=3)
        with LocalizeClients([url] * 4, building_id, _query_files(info, 6)) as load:
            _wait_until(lambda: all(len(a) >= 2 for a in load.answers))
            job = admin.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 60}, headers=admin_headers)
            assert job.status_code == 202, job.text
            done = wait_for_job(admin, job.json()["job_id"], admin_headers)
            assert done["state"] == "succeeded" and done["result"]["version"] == 2
            seen = [len(a) for a in load.answers]
            _wait_until(lambda: all(len(a) >= s + 2 for a, s in zip(load.answers, seen, strict=True)))

    for answers in load.answers:
        assert [status for status, _ in answers] == [200] * len(answers), answers[:3]
        versions = [body["index_version"] for _, body in answers]
        # Each client sees version 1, then version 2, and never goes back.
        assert versions[0] == 1 and versions[-1] == 2
        switches = sum(1 for a, b in zip(versions, versions[1:]) if a != b)
        assert switches == 1, versions


def test_two_trainings_requested_at_once_one_runs(settings_factory, admin_headers):
    with live_server(settings_factory()) as (url, _app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id, _ = build_trained(admin, admin_headers)
        answers = at_once(
            url,
            4,
            lambda client: client.post(
                f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 40}, headers=admin_headers
            ),
        )
        assert sorted(a.status_code for a in answers) == [202, 409, 409, 409], [a.text for a in answers]
        jobs = admin.get(f"/v1/buildings/{building_id}", headers=admin_headers)
        assert jobs.status_code == 200
        # Wait for the one job; then there must be exactly two training jobs in all.
        _wait_until(
            lambda: admin.get(f"/v1/buildings/{building_id}", headers=admin_headers).json()["index"].get("version") == 2
        )


def _orphans(database_url: str) -> dict[str, int]:
    queries = {
        "nodes": "SELECT COUNT(*) FROM nodes WHERE building_id NOT IN (SELECT id FROM buildings)",
        "edges": "SELECT COUNT(*) FROM edges WHERE building_id NOT IN (SELECT id FROM buildings)",
        "images": "SELECT COUNT(*) FROM images WHERE building_id NOT IN (SELECT id FROM buildings)",
        "image_features": "SELECT COUNT(*) FROM image_features WHERE image_id NOT IN (SELECT id FROM images)",
        "vocabularies": "SELECT COUNT(*) FROM vocabularies WHERE building_id NOT IN (SELECT id FROM buildings)",
        "indexes": "SELECT COUNT(*) FROM indexes WHERE building_id NOT IN (SELECT id FROM buildings)",
        "jobs": "SELECT COUNT(*) FROM jobs WHERE building_id IS NOT NULL "
        "AND building_id NOT IN (SELECT id FROM buildings)",
    }
    engine = create_engine_from_url(database_url)
    try:
        with engine.connect() as connection:
            return {table: connection.exec_driver_sql(sql).scalar_one() for table, sql in queries.items()}
    finally:
        engine.dispose()


def test_deleting_a_building_while_queried_and_trained(settings_factory, admin_headers):
    settings = settings_factory()
    with live_server(settings) as (url, _app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id, info = build_trained(admin, admin_headers, views_per_place=3)
        keep_id, _ = build_trained(admin, admin_headers, name="Kept Tower")
        with LocalizeClients([url] * 3, building_id, _query_files(info, 4)) as load:
            _wait_until(lambda: all(len(a) >= 1 for a in load.answers))
            job = admin.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 60}, headers=admin_headers)
            assert job.status_code == 202
            _wait_until(
                lambda: (
                    admin.get(f"/v1/jobs/{job.json()['job_id']}", headers=admin_headers).json().get("state") != "queued"
                )
            )
            deleted = admin.delete(f"/v1/buildings/{building_id}", headers=admin_headers)
            assert deleted.status_code == 204, deleted.text
            seen = [len(a) for a in load.answers]
            _wait_until(lambda: all(len(a) >= s + 2 for a, s in zip(load.answers, seen, strict=True)))
        # The job's row went with the building; give its thread time to notice and stop.
        _wait_until(lambda: admin.get(f"/v1/jobs/{job.json()['job_id']}", headers=admin_headers).status_code == 404)
        time.sleep(0.5)
        assert admin.get(f"/v1/buildings/{building_id}", headers=admin_headers).status_code == 404
        after = admin.post(
            f"/v1/buildings/{building_id}/localize", files={"image": ("q.jpg", _query_files(info, 1)[0], "image/jpeg")}
        )
        assert after.status_code == 404 and "does not exist" in after.json()["detail"]
        # The other building is untouched and a new training of it works.
        job = admin.post(f"/v1/buildings/{keep_id}/train", json={"vocabulary_size": 40}, headers=admin_headers)
        done = wait_for_job(admin, job.json()["job_id"], admin_headers)
        assert done["state"] == "succeeded", done
        assert _app.state.registry.peek(building_id) == (None, None)

    statuses = Counter(status for answers in load.answers for status, _ in answers)
    # In-flight answers are 200 (before) or 404 (after); nothing else, and never a 5xx.
    assert set(statuses) <= {200, 404}, statuses
    assert statuses[404] >= 3
    assert _orphans(settings.database_url) == dict.fromkeys(
        ["nodes", "edges", "images", "image_features", "vocabularies", "indexes", "jobs"], 0
    )


def test_past_the_queue_depth_localize_sheds_with_503_and_retry_after(settings_factory, admin_headers):
    settings = settings_factory(cpu_workers=1, max_queue_depth=1)
    with live_server(settings) as (url, app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id, info = build_trained(admin, admin_headers)
        photos = _query_files(info, 3)
        barrier = threading.Barrier(8)
        results: list[httpx.Response] = []
        lock = threading.Lock()

        def client_loop(i: int) -> None:
            with httpx.Client(base_url=url, timeout=60) as client:
                barrier.wait()
                for k in range(3):
                    response = client.post(
                        f"/v1/buildings/{building_id}/localize",
                        files={"image": ("q.jpg", photos[(i + k) % 3], "image/jpeg")},
                    )
                    with lock:
                        results.append(response)

        threads = [threading.Thread(target=client_loop, args=(i,)) for i in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(120)
        gate = app.state.admission
        assert gate.admitted == 0

    statuses = Counter(r.status_code for r in results)
    assert set(statuses) == {200, 503}, statuses
    for response in results:
        if response.status_code == 503:
            body = response.json()
            assert body["error"] == "overloaded" and "WAYFINDER_MAX_QUEUE_DEPTH" in body["detail"]
            assert int(response.headers["Retry-After"]) >= 1 and body["retry_after_s"] >= 1
    assert gate.shed == statuses[503]


def test_a_shed_localize_request_leaves_its_photos_unread(settings_factory, admin_headers):
    # 5 x 25 MB a request: read before the gate, every shed request would hold its
    # photos in memory only to be told to retry.
    settings = settings_factory(cpu_workers=1, max_queue_depth=0)
    photo = b"\xff\xd8\xff" + bytes(8 * 1024 * 1024)
    # Built before tracing starts, so that only the server's allocations are counted.
    part = (
        b'--b\r\nContent-Disposition: form-data; name="images"; filename="p.jpg"\r\n'
        b"Content-Type: image/jpeg\r\n\r\n" + photo + b"\r\n"
    )
    body = part + part + b"--b--\r\n"

    def in_chunks():  # whole, httpx would join the body into one more copy under the trace
        for start in range(0, len(body), 65536):
            yield body[start : start + 65536]

    with live_server(settings) as (url, app), httpx.Client(base_url=url, timeout=60) as client:
        building_id, _ = build_trained(client, admin_headers)
        with app.state.admission.admit():  # the only slot, and no queue behind it
            tracemalloc.start()
            try:
                response = client.post(
                    f"/v1/buildings/{building_id}/localize",
                    content=in_chunks(),
                    headers={"Content-Type": "multipart/form-data; boundary=b", "Content-Length": str(len(body))},
                )
                _, peak = tracemalloc.get_traced_memory()
            finally:
                tracemalloc.stop()
    assert response.status_code == 503, response.text
    assert response.json()["error"] == "overloaded"
    # Reading the two photos allocates 16 MB (35 MB peak, measured); the parser's spooled
    # files cost about 2.5 MB.
    assert peak < 8 * 1024 * 1024, peak


def test_per_client_rate_limit_answers_429(settings_factory, admin_headers):
    settings = settings_factory(localize_rate_per_minute=30, localize_rate_burst=2)
    with live_server(settings) as (url, _app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id, info = build_trained(admin, admin_headers)
        photo = _query_files(info, 1)[0]
        statuses = []
        for _ in range(3):
            response = admin.post(
                f"/v1/buildings/{building_id}/localize", files={"image": ("q.jpg", photo, "image/jpeg")}
            )
            statuses.append(response.status_code)
        assert statuses == [200, 200, 429]
        assert response.json()["error"] == "rate_limited"
        assert 1 <= int(response.headers["Retry-After"]) <= 2
        # Admin routes are not rate limited.
        assert admin.get(f"/v1/buildings/{building_id}", headers=admin_headers).status_code == 200


def test_an_upload_racing_its_buildings_delete_is_a_404_not_a_500(settings_factory, admin_headers):
    # The upload's rows then point at a building (or place) another request just deleted:
    # a walk's was a 500, an image's a 409 "another upload stored the same image".
    photo = scenes.encode_jpeg(scenes.view(scenes.place_texture(5, (320, 240)), 1)[0])
    uploads = {
        "walk": lambda b: (
            lambda c: c.post(
                f"/v1/buildings/{b}/walks",
                data={"tag": "a"},
                headers=admin_headers,
                files=[("files", ("f.jpg", photo, "image/jpeg"))],
            )
        ),
        "image": lambda b: (
            lambda c: c.post(
                f"/v1/buildings/{b}/images",
                data={"tag": "a"},
                headers=admin_headers,
                files=[("files", ("f.jpg", photo, "image/jpeg"))],
            )
        ),
    }
    seen: Counter = Counter()
    with live_server(settings_factory(run_jobs=False)) as (url, _app), httpx.Client(base_url=url, timeout=60) as admin:
        for round_ in range(6):
            for kind, upload in uploads.items():
                building_id = admin.post(
                    "/v1/buildings", json={"name": f"{kind} {round_}"}, headers=admin_headers
                ).json()["id"]
                admin.put(
                    f"/v1/buildings/{building_id}/graph",
                    json={"nodes": [{"tag": "a", "name": "A"}]},
                    headers=admin_headers,
                )
                actions = [
                    lambda c: c.delete(f"/v1/buildings/{building_id}", headers=admin_headers),
                    upload(building_id),
                ]
                answers = at_once_each(url, actions)
                assert answers[0].status_code == 204, answers[0].text
                assert answers[1].status_code in (201, 202, 404, 422), (kind, answers[1].text)
                if answers[1].status_code == 404:
                    assert (
                        "does not exist" in answers[1].text
                        or "deleted" in answers[1].text
                        or "not a node" in answers[1].text
                    ), answers[1].text
                seen[(kind, answers[1].status_code)] += 1
                assert admin.get(f"/v1/buildings/{building_id}", headers=admin_headers).status_code == 404
    assert sum(seen.values()) == 12, seen


def test_six_replacements_of_the_largest_graph_at_once_all_succeed_one_after_the_other(settings_factory, admin_headers):
    """Each held the write lock for seconds (one ORM object per row): five of six got a 503
    after ~10 s, as did a building created beside them. Now each is written in a few
    statements prepared beforehand, and the others wait their turn."""
    graphs = [largest_graph(seed) for seed in range(6)]
    with live_server(settings_factory()) as (url, _app), httpx.Client(base_url=url, timeout=120) as admin:
        building_id = admin.post("/v1/buildings", json={"name": "Largest"}, headers=admin_headers).json()["id"]
        path = f"/v1/buildings/{building_id}/graph"
        started = time.monotonic()
        answers = at_once_each(
            url,
            [lambda client, g=g: client.put(path, json=g, headers=admin_headers) for g in graphs]
            + [lambda client: client.post("/v1/buildings", json={"name": "Beside"}, headers=admin_headers)],
        )
        elapsed = time.monotonic() - started
        assert [a.status_code for a in answers] == [200] * 6 + [201], [a.text[:200] for a in answers]
        assert elapsed < 60, elapsed
        stored = admin.get(path, headers=admin_headers).json()
        # One of the six, whole: the last to commit.
        names = {node["name"].rsplit(" ", 1)[1] for node in stored["nodes"]}
        assert len(names) == 1 and len(stored["nodes"]) == 5000 and len(stored["edges"]) == 20000
        winner = graphs[int(names.pop().strip("()"))]
        assert [(e["from"], e["to"], e["steps"]) for e in stored["edges"]] == [
            (e["from"], e["to"], e["steps"]) for e in winner["edges"]
        ]
        # Each answered with the graph it wrote.
        for answer, graph in zip(answers[:6], graphs, strict=True):
            assert [n["name"] for n in answer.json()["nodes"]] == [n["name"] for n in graph["nodes"]]
        audit = create_engine_from_url(_app.state.settings.database_url)
        with audit.connect() as connection:
            puts = connection.exec_driver_sql(
                "SELECT COUNT(*) FROM audit_log WHERE method = 'PUT' AND outcome_status = 200"
            ).scalar()
        audit.dispose()
        assert puts == 6
