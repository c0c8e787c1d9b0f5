"""The traffic of tests/docker/run.sh: what a user does to the compose stacks, over HTTP
from the host, one phase per run (the shell script starts, kills and restarts containers
between phases). Every phase exits non-zero with a message when something is wrong.

  default URL            the SQLite service: health, a building made and read back
  default-check URL      after a restart: that building is still there
  map URL DIR            a small synthetic building imported and trained with
                         ``wayfinder import --url`` through the proxy, then localized
  retrain URL DIR CID    a second training; the worker container CID is killed with
                         SIGKILL mid-job; the restarted worker finishes it
  check URL DIR          after the stack's restart: same images, same version, same answers

DIR keeps the building's description between phases (``state.json``).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from tests.conftest import graph_for
from tests.faults.server import (
    Building,
    image_hashes,
    localize_answers,
    query_images,
    wait_for_job,
    wait_until_working,
    wayfinder_command,
)
from tests.utils import scenes

TOKEN = os.environ["WAYFINDER_ADMIN_TOKEN"]
NAME = "Docker Tower"
PLACES = 5
VIEWS = 3
SEED = 300
# Each query is sent this many times, so that nginx's round robin gives both replicas some.
ROUNDS = 2
HTTP_TIMEOUT_S = 120.0


def _client(url: str) -> httpx.Client:
    return httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=HTTP_TIMEOUT_S)


def _building(state: dict) -> Building:
    tags = state["tags"]
    return Building(state["id"], tags, {tag: scenes.place_texture(SEED + p) for p, tag in enumerate(tags)})


def _answers(http: httpx.Client, building: Building) -> list[tuple]:
    return localize_answers(http, building.id, query_images(building) * ROUNDS)


def _check_answers(answers: list[tuple], building: Building, version: int) -> None:
    """Every answer from ``version``; most localized, none at a wrong place."""
    assert {a[3] for a in answers} == {version}, f"index versions {answers}"
    localized = [a for a in answers if a[0] == "localized"]
    assert len(localized) >= len(answers) - ROUNDS, f"too few localized: {answers}"
    expected = building.tags * ROUNDS
    wrong = [(a, tag) for a, tag in zip(answers, expected) if a[0] == "localized" and a[1] != tag]
    assert not wrong, f"localized at the wrong place: {wrong}"


def _save(folder: Path, state: dict) -> None:
    (folder / "state.json").write_text(json.dumps(state))


def _load(folder: Path) -> dict:
    return json.loads((folder / "state.json").read_text())


def default(url: str) -> None:
    with _client(url) as http:
        assert http.get("/health").json()["status"] == "ok"
        response = http.post("/v1/buildings", json={"name": "Docker Default"})
        assert response.status_code == 201, response.text
        building_id = response.json()["id"]
        assert http.get(f"/v1/buildings/{building_id}").json()["name"] == "Docker Default"
        # The installed package carries the web pages (package data), not only the checkout.
        for page in ("/app/", "/app/icons/icon-192.png", "/map/", "/web/common/api.js"):
            response = http.get(page)
            assert response.status_code == 200 and response.headers["content-security-policy"], (page, response)
    print(f"default: building {building_id} made on SQLite; the web pages served")


def default_check(url: str) -> None:
    with _client(url) as http:
        names = [b["name"] for b in http.get("/v1/buildings").json()["buildings"]]
    assert names == ["Docker Default"], names
    print("default: the building is still there after the restart")


def map_building(url: str, folder: Path) -> None:
    """Writes the photos, a manifest and a graph to ``folder``, and imports them as a user would."""
    tags = [f"place-{p}" for p in range(PLACES)]
    rows = []
    for p, tag in enumerate(tags):
        for i, image in enumerate(scenes.sequence(scenes.place_texture(SEED + p), 1000 * (p + 1) + SEED, VIEWS)):
            name = f"{tag}-{i}.jpg"
            (folder / name).write_bytes(scenes.encode_jpeg(image))
            rows.append({"path": name, "tag": tag, "walk": f"walk-{p}", "frame": i})
    with (folder / "manifest.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["path", "tag", "walk", "frame"])
        writer.writeheader()
        writer.writerows(rows)
    (folder / "graph.json").write_text(json.dumps(graph_for(tags)))
    command = [
        *wayfinder_command(),
        "import",
        NAME,
        str(folder / "manifest.csv"),
        "--graph",
        str(folder / "graph.json"),
        "--train",
        "--vocabulary-size",
        "50",
        "--url",
        url,
        "--token",
        TOKEN,
    ]
    started = time.monotonic()
    done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"wayfinder import failed ({done.returncode}):\n{done.stdout}\n{done.stderr[-3000:]}"
    print(f"map: imported {len(rows)} photos and trained in {time.monotonic() - started:.1f} s")
    with _client(url) as http:
        building_id = next(b["id"] for b in http.get("/v1/buildings").json()["buildings"] if b["name"] == NAME)
        building = _building({"id": building_id, "tags": tags})
        started = time.monotonic()
        answers = _answers(http, building)
        _check_answers(answers, building, version=1)
        print(f"map: {len(answers)} localizations in {time.monotonic() - started:.1f} s: {answers}")
        _save(folder, {"id": building_id, "tags": tags, "images": image_hashes(http, building_id)})


def _kill_container(container: str) -> int:
    """SIGKILL to the container's first process, as a crash: unlike ``docker kill``, the
    restart policy then applies. Returns the killed process id."""
    pid = int(
        subprocess.run(
            ["docker", "inspect", "-f", "{{.State.Pid}}", container],
            check=True,
            capture_output=True,
            text=True,
            timeout=30,
        ).stdout
    )
    assert pid > 0, f"container {container} is not running"
    os.kill(pid, signal.SIGKILL)
    return pid


def retrain(url: str, folder: Path, worker: str) -> None:
    state = _load(folder)
    with _client(url) as http:
        building = _building(state)
        response = http.post(f"/v1/buildings/{building.id}/train", json={"vocabulary_size": 80})
        assert response.status_code == 202, response.text
        job_id = response.json()["job_id"]
        working = wait_until_working(http, job_id, timeout_s=300)
        pid = _kill_container(worker)
        killed_at = time.monotonic()
        print(f"retrain: killed the worker (pid {pid}) at progress {working['progress']:.2f} of job {job_id}")
        time.sleep(1.0)
        assert http.get(f"/v1/jobs/{job_id}").json()["state"] == "running"
        done = wait_for_job(http, job_id, timeout_s=600)
        assert done["state"] == "succeeded" and done["result"]["version"] == 2, done
        print(f"retrain: job {job_id} succeeded {time.monotonic() - killed_at:.1f} s after the kill")
        # Both replicas follow the new version through the database within their poll interval.
        deadline = time.monotonic() + 60
        while True:
            answers = _answers(http, building)
            if {a[3] for a in answers} == {2} or time.monotonic() > deadline:
                break
            time.sleep(1.0)
        _check_answers(answers, building, version=2)
        print(f"retrain: version 2 served: {answers}")
        state["answers"] = [list(a) for a in answers]
        _save(folder, state)


def check(url: str, folder: Path) -> None:
    state = _load(folder)
    with _client(url) as http:
        building = _building(state)
        assert image_hashes(http, building.id) == state["images"], "the images changed"
        answers = _answers(http, building)
        _check_answers(answers, building, version=2)
        assert answers == [tuple(a) for a in state["answers"]], (answers, state["answers"])
    print(f"check: {len(state['images'])} images, version 2 and the same answers after the restart")


def main(argv: list[str]) -> int:
    phase, url, *rest = argv
    phases = {
        "default": lambda: default(url),
        "default-check": lambda: default_check(url),
        "map": lambda: map_building(url, Path(rest[0])),
        "retrain": lambda: retrain(url, Path(rest[0]), rest[1]),
        "check": lambda: check(url, Path(rest[0])),
    }
    try:
        phases[phase]()
    except AssertionError as exc:
        print(f"{phase}: FAILED: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
