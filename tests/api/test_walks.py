"""Walk-through uploads over HTTP: videos and frame runs become key-frame images.

Truth: synthetic walks we film ourselves (``cv2.VideoWriter``, MJPG in .avi) over
seeded textures: a slow pan with still stretches (``synthetic_walk``), whose
moving and still frames we know; and, for learn=propose, views of a trained
place followed by a texture the building has never seen.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from sqlalchemy import func, select

from app.cli import main as cli_main
from app.models import Image, Job, Walk, WalkKeyframe, WalkUpload
from app.services import walks
from tests.conftest import ADMIN_TOKEN, build_trained, graph_for, wait_for_job
from tests.utils import scenes
from tests.utils.live import live_server
from tests.utils.matroska import retime
from tests.vision.test_keyframes import synthetic_walk

FPS = 10.0  # synthetic_walk: 110 frames -> an 11 s video; sampled at the default 2 fps -> 22 frames


def write_video(path: Path, frames: list[np.ndarray], fps: float = FPS) -> Path:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG to .avi")
    for frame in frames:
        writer.write(frame if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


@pytest.fixture(scope="module")
def walk_avi(tmp_path_factory) -> bytes:
    frames, _ = synthetic_walk()
    return write_video(tmp_path_factory.mktemp("walk") / "walk.avi", frames).read_bytes()


def _building(client, headers, tags=("hall", "lift")) -> int:
    building_id = client.post("/v1/buildings", json={"name": "Walk Tower"}, headers=headers).json()["id"]
    assert (
        client.put(f"/v1/buildings/{building_id}/graph", json=graph_for(list(tags)), headers=headers).status_code == 200
    )
    return building_id


def _count(client, model, *where) -> int:
    with client.app.state.session_factory() as session:
        return int(session.scalar(select(func.count()).select_from(model).where(*where)))


def _post_walk(client, headers, building_id, data=None, video=None, files=None, video_name="walk.avi"):
    parts = []
    if video is not None:
        parts.append(("video", (video_name, video, "video/x-msvideo")))
    for name, content in files or []:
        parts.append(("files", (name, content, "image/jpeg")))
    return client.post(f"/v1/buildings/{building_id}/walks", data=data or {}, files=parts, headers=headers)


def _run(client, headers, building_id, **kwargs) -> tuple[dict, dict]:
    response = _post_walk(client, headers, building_id, **kwargs)
    assert response.status_code == 202, response.text
    created = response.json()
    job = wait_for_job(client, created["job_id"], headers)
    walk = client.get(f"/v1/buildings/{building_id}/walks/{created['walk_id']}", headers=headers).json()
    return job, walk


def test_video_walk_stores_only_key_frames_with_the_tag(app_client, admin_headers, walk_avi):
    building_id = _building(app_client, admin_headers)
    job, walk = _run(app_client, admin_headers, building_id, video=walk_avi, data={"tag": "hall", "walk": "w1"})
    assert job["state"] == "succeeded", job
    result = job["result"]
    assert result["frames_seen"] == 22
    assert 2 <= result["frames_kept"] < result["frames_seen"]
    assert result["stored"] == result["frames_kept"] and result["duplicates"] == 0
    assert result["tagged"]["frames_seen"] == 22 and result["threshold"] == 0.25
    assert walk["state"] == "stored" and walk["result"] == result and walk["name"] == "w1"
    stored = app_client.get(f"/v1/buildings/{building_id}/images", headers=admin_headers).json()["images"]
    assert len(stored) == result["frames_kept"]
    assert {image["tag"] for image in stored} == {"hall"} and {image["walk"] for image in stored} == {"w1"}
    orders = [image["order"] for image in stored]
    assert orders[0] == 0 and orders == sorted(orders) and len(set(orders)) == len(orders)
    assert all(image["keypoints"] > 0 and image["content_type"] == "image/jpeg" for image in stored)
    # The upload is gone once the job has run.
    assert _count(app_client, WalkUpload) == 0


def test_variable_rate_matroska_walk_is_whole(app_client, admin_headers, tmp_path):
    # A phone that halves its rate halfway through: 55 frames at 10 fps, then 55 at 5 fps,
    # 16.4 s by the frames' own times. Matroska has no frame count, and FFmpeg's estimate
    # (the duration at 10 fps) once made this walk a "truncated or corrupt" 422.
    frames, _ = synthetic_walk()
    times_ms = [100 * i for i in range(55)] + [5400 + 200 * (j + 1) for j in range(55)]
    even = write_video(tmp_path / "even.mkv", frames)
    building_id = _building(app_client, admin_headers)
    job, walk = _run(
        app_client,
        admin_headers,
        building_id,
        video=retime(even.read_bytes(), times_ms),
        video_name="walk.mkv",
        data={"tag": "hall"},
    )
    assert job["state"] == "succeeded", job
    assert job["result"]["frames_seen"] == 33  # 0, 0.5, ..., 16 s at the default 2 fps
    assert walk["state"] == "stored"


def test_segments_tag_each_stretch(app_client, admin_headers, walk_avi):
    building_id = _building(app_client, admin_headers)
    segments = [{"start_s": 5.5, "end_s": 20, "tag": "lift"}, {"start_s": 0, "end_s": 5.5, "tag": "hall"}]
    job, walk = _run(app_client, admin_headers, building_id, video=walk_avi, data={"segments": json.dumps(segments)})
    assert job["state"] == "succeeded", job
    by_tag = {s["tag"]: s for s in job["result"]["segments"]}
    # Sorted by start; frames at 0, 0.5, ... 10.5 s: 11 before 5.5 s, 11 after.
    assert [s["tag"] for s in job["result"]["segments"]] == ["hall", "lift"]
    assert by_tag["hall"]["frames_seen"] == 11 and by_tag["lift"]["frames_seen"] == 11
    assert by_tag["hall"]["frames_kept"] >= 1 and by_tag["lift"]["frames_kept"] >= 1
    stored = app_client.get(f"/v1/buildings/{building_id}/images", headers=admin_headers).json()["images"]
    for image in stored:
        assert image["tag"] == ("hall" if image["order"] < 11 else "lift")
        assert image["walk"] == f"walk-{walk['id']}"
    assert sum(s["stored"] for s in job["result"]["segments"]) == len(stored)


def test_files_walk_keeps_the_original_stills(app_client, admin_headers):
    building_id = _building(app_client, admin_headers)
    frames, _ = synthetic_walk()
    stills = [(f"f{i:03d}.jpg", scenes.encode_jpeg(frame)) for i, frame in enumerate(frames[::2])]  # 55 frames
    segments = [{"start_s": 30, "end_s": 55, "tag": "lift"}]  # 1 fps: frames 30..54
    job, _ = _run(
        app_client,
        admin_headers,
        building_id,
        files=stills,
        data={"tag": "hall", "segments": json.dumps(segments), "walk": "stills"},
    )
    assert job["state"] == "succeeded", job
    result = job["result"]
    assert result["source"] == "files" and result["frames_seen"] == 55
    assert 2 <= result["frames_kept"] < 55
    assert result["outside_segments"]["frames_seen"] == 30 and result["segments"][0]["frames_seen"] == 25
    stored = app_client.get(f"/v1/buildings/{building_id}/images", headers=admin_headers).json()["images"]
    import hashlib

    sha_of = {hashlib.sha256(content).hexdigest(): i for i, (_, content) in enumerate(stills)}
    for image in stored:
        assert sha_of[image["sha256"]] == image["order"]  # the uploaded bytes themselves, at their index
        assert image["tag"] == ("lift" if image["order"] >= 30 else "hall")


def test_bad_requests_are_refused_and_store_nothing(app_client, admin_headers, walk_avi):
    building_id = _building(app_client, admin_headers)
    garbage = np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8).tobytes()
    still = ("a.jpg", scenes.encode_jpeg(scenes.place_texture(1)))
    cases = [
        (dict(video=garbage, data={"tag": "hall"}), 422, "video"),
        (dict(video=b"", data={"tag": "hall"}), 422, "empty"),
        (dict(video=walk_avi[:4096], data={"tag": "hall"}), 422, "video"),
        (dict(files=[("x.jpg", b"not an image")], data={"tag": "hall"}), 422, "x.jpg"),
        (dict(video=walk_avi, data={"tag": "nowhere"}), 422, "nowhere"),
        (dict(video=walk_avi, data={"segments": json.dumps([{"start_s": 0, "end_s": 3, "tag": "roof"}])}), 422, "roof"),
        (
            dict(
                video=walk_avi,
                data={
                    "segments": json.dumps(
                        [{"start_s": 0, "end_s": 5, "tag": "hall"}, {"start_s": 4, "end_s": 8, "tag": "lift"}]
                    )
                },
            ),
            422,
            "overlap",
        ),
        (
            dict(video=walk_avi, data={"segments": json.dumps([{"start_s": 3, "end_s": 2, "tag": "hall"}])}),
            422,
            "greater",
        ),
        (
            dict(video=walk_avi, data={"segments": json.dumps([{"start_s": 30, "end_s": 40, "tag": "hall"}])}),
            422,
            "after the walk",
        ),
        (dict(video=walk_avi, data={"segments": "[{"}), 422, "JSON"),
        (dict(video=walk_avi, data={}), 422, "tag"),
        (dict(data={"tag": "hall"}), 422, "neither"),
        (dict(video=walk_avi, files=[still], data={"tag": "hall"}), 422, "both"),
        (dict(video=walk_avi, data={"tag": "hall", "learn": "maybe"}), 422, "propose"),
        (dict(video=walk_avi, data={"learn": "propose"}), 409, "train"),
    ]
    for kwargs, status, words in cases:
        response = _post_walk(app_client, admin_headers, building_id, **kwargs)
        assert response.status_code == status, (kwargs.get("data"), response.text)
        assert words.lower() in response.json()["detail"].lower(), response.json()
    assert _count(app_client, Walk) == 0 and _count(app_client, WalkUpload) == 0 and _count(app_client, Job) == 0
    assert (
        app_client.post(
            f"/v1/buildings/{building_id}/walks", data={"tag": "hall"}, files=[("video", ("w.avi", walk_avi))]
        ).status_code
        == 401
    )
    assert _post_walk(app_client, admin_headers, 999, video=walk_avi, data={"tag": "hall"}).status_code == 404


def test_limits_give_413(settings_factory, make_client, admin_headers, walk_avi):
    settings = settings_factory(walk_max_duration_s=5.0, walk_max_frames=3, max_upload_bytes=len(walk_avi))
    with make_client(settings) as client:
        building_id = _building(client, admin_headers)
        too_long = _post_walk(client, admin_headers, building_id, video=walk_avi, data={"tag": "hall"})
        assert too_long.status_code == 413 and "11.0 s" in too_long.json()["detail"]
        still = scenes.encode_jpeg(scenes.place_texture(2))
        too_many = _post_walk(
            client, admin_headers, building_id, files=[(f"{i}.jpg", still) for i in range(4)], data={"tag": "hall"}
        )
        assert too_many.status_code == 413 and "limit is 3" in too_many.json()["detail"]
        big = _post_walk(client, admin_headers, building_id, files=[("big.jpg", walk_avi + b"x")], data={"tag": "hall"})
        assert big.status_code == 413
        assert _count(client, Walk) == 0


def test_failed_job_stores_nothing(app_client, admin_headers, walk_avi):
    building_id = _building(app_client, admin_headers)
    # Cut in half: the header and first frames are intact, so the request's probe passes;
    # the job finds the truncation only after sampling, and must leave the map untouched.
    job, walk = _run(app_client, admin_headers, building_id, video=walk_avi[: len(walk_avi) // 2], data={"tag": "hall"})
    assert job["state"] == "failed" and "truncated" in job["error"]
    assert walk["state"] == "failed" and "truncated" in walk["error"] and walk["result"] is None
    assert _count(app_client, Image) == 0 and _count(app_client, WalkUpload) == 0
    # A finished walk can be deleted; a stored/failed walk cannot be confirmed.
    confirm = app_client.post(
        f"/v1/buildings/{building_id}/walks/{walk['id']}/confirm",
        json={"segments": [{"index": 0, "skip": True}]},
        headers=admin_headers,
    )
    assert confirm.status_code == 409
    assert (
        app_client.delete(f"/v1/buildings/{building_id}/walks/{walk['id']}", headers=admin_headers).status_code == 204
    )
    assert app_client.get(f"/v1/buildings/{building_id}/walks/{walk['id']}", headers=admin_headers).status_code == 404


@pytest.fixture
def learning_building(settings_factory, make_client, admin_headers, monkeypatch):
    """conftest's trained building, on an app whose key-frame threshold (0.08) keeps every
    frame of the short learn video below, so each of its frames is localized and checked
    (at the default 0.25 these mild views of one texture give one key frame a place)."""
    monkeypatch.setattr(walks, "KEYFRAMES", replace(walks.KEYFRAMES, threshold=0.08))
    with make_client(settings_factory()) as client:
        building_id, info = build_trained(client, admin_headers)
        yield client, building_id, info


def _known_then_unseen(info, tmp_path: Path) -> bytes:
    """A 2 fps video: 5 views of place-0 (what the building knows), then 5 of a texture it has never seen."""
    known = [scenes.view(info.textures["place-0"], seed=500 + i)[0] for i in range(5)]
    unseen_texture = scenes.place_texture(99_123)
    unseen = [scenes.view(unseen_texture, seed=600 + i)[0] for i in range(5)]
    return write_video(tmp_path / "learn.avi", known + unseen, fps=2.0).read_bytes()


def test_propose_then_confirm_learns_a_new_place(learning_building, tmp_path):
    client, building_id, info = learning_building
    headers = info.headers
    images_before = _count(client, Image)
    job, walk = _run(
        client,
        headers,
        building_id,
        video=_known_then_unseen(info, tmp_path),
        data={"learn": "propose", "walk": "trial"},
    )
    assert job["state"] == "succeeded", job
    proposal = walk["proposal"]
    assert walk["state"] == "proposed" and proposal == job["result"]
    assert proposal["frames_seen"] == 10 and proposal["frames_kept"] == 10
    segments = proposal["segments"]
    # Every key frame of the first 2.5 s is the known place, every later one matches nothing.
    keyframes = [(s, k) for s in segments for k in s["keyframes"]]
    assert [k for _, k in keyframes] == list(range(proposal["frames_kept"]))
    times = {}
    with client.app.state.session_factory() as session:
        for kf in session.scalars(select(WalkKeyframe).where(WalkKeyframe.walk_id == walk["id"])):
            times[kf.position] = kf.timestamp_s
    for segment, position in keyframes:
        if times[position] < 2.5:
            assert segment["matched"] and segment["tag"] == "place-0", segments
        else:
            assert not segment["matched"] and segment["tag"] is None, segments
    assert segments[0]["matched"] and segments[0]["confidence"] >= 0.8 and segments[0]["name"]
    assert segments[0]["start_s"] == 0.0 and segments[-1]["end_s"] == 4.5
    # The segments tile the walk: each ends where the next starts (the times the mapper confirms by).
    assert len(segments) >= 2 and [s["end_s"] for s in segments[:-1]] == [s["start_s"] for s in segments[1:]]
    assert proposal["matched"] and proposal["unmatched"]
    # The mapper can look at a proposed key frame before naming the place.
    content = client.get(
        f"/v1/buildings/{building_id}/walks/{walk['id']}/keyframes/{segments[-1]['keyframes'][0]}/content",
        headers=headers,
    )
    assert content.status_code == 200 and content.headers["content-type"] == "image/jpeg"
    assert cv2.imdecode(np.frombuffer(content.content, np.uint8), cv2.IMREAD_COLOR).shape == (480, 640, 3)
    assert (
        client.get(f"/v1/buildings/{building_id}/walks/{walk['id']}/keyframes/999/content", headers=headers).status_code
        == 404
    )
    # Nothing enters the map before confirmation.
    assert _count(client, Image) == images_before
    assert _count(client, WalkKeyframe, WalkKeyframe.walk_id == walk["id"]) == proposal["frames_kept"]

    url = f"/v1/buildings/{building_id}/walks/{walk['id']}/confirm"
    new_place = {"tag": "place-new", "name": "New place", "floor": 0, "connect_to": [{"tag": "place-0", "steps": 7}]}
    bad = [
        ({"segments": [{"index": 99, "skip": True}]}, "not a proposed segment"),
        ({"segments": [{"index": 0, "tag": "nowhere"}]}, "nowhere"),
        ({"segments": [{"index": 0, "tag": "place-0", "skip": True}]}, "exactly one"),
        ({"segments": [{"index": 0, "new_place": {**new_place, "tag": "place-1"}}]}, "already a node"),
        (
            {"segments": [{"index": 0, "new_place": {**new_place, "connect_to": [{"tag": "place-0", "steps": 0}]}}]},
            "steps",
        ),
        (
            {"segments": [{"index": 0, "new_place": {**new_place, "connect_to": [{"tag": "x", "steps": 3}]}}]},
            "unknown tag",
        ),
    ]
    for body, words in bad:
        response = client.post(url, json=body, headers=headers)
        assert response.status_code == 422, response.text
        assert words in response.json()["detail"], response.json()
    assert _count(client, Image) == images_before
    assert "place-new" not in {
        n["tag"] for n in client.get(f"/v1/buildings/{building_id}/graph", headers=headers).json()["nodes"]
    }

    decisions, created = [], False
    for segment in segments:
        if segment["matched"]:
            decisions.append({"index": segment["index"], "tag": segment["tag"]})
        elif not created:
            decisions.append({"index": segment["index"], "new_place": new_place})
            created = True
        else:
            decisions.append({"index": segment["index"], "tag": "place-new"})
    response = client.post(url, json={"segments": decisions}, headers=headers)
    assert response.status_code == 200, response.text
    result = response.json()["result"]
    assert response.json()["state"] == "stored" and result["created_places"] == ["place-new"]
    assert result["stored"] + result["duplicates"] == proposal["frames_kept"]
    graph = client.get(f"/v1/buildings/{building_id}/graph", headers=headers).json()
    assert {"tag": "place-new", "name": "New place", "floor": 0, "x": None, "y": None} in graph["nodes"]
    assert any(e["from"] == "place-new" and e["to"] == "place-0" and e["steps"] == 7 for e in graph["edges"])
    assert len(graph["edges"]) == 3  # the two original edges survive the graph update
    stored = client.get(f"/v1/buildings/{building_id}/images?tag=place-new", headers=headers).json()["images"]
    assert stored and all(image["walk"] == "trial" for image in stored)
    assert len(stored) == sum(s["frames"] for s in segments if not s["matched"])
    assert _count(client, WalkKeyframe) == 0
    assert client.post(url, json={"segments": decisions}, headers=headers).status_code == 409


def test_proposal_can_be_skipped_or_deleted(learning_building, tmp_path):
    client, building_id, info = learning_building
    headers = info.headers
    video = _known_then_unseen(info, tmp_path)
    images_before = _count(client, Image)
    _, walk = _run(client, headers, building_id, video=video, data={"learn": "propose"})
    assert walk["state"] == "proposed"
    assert client.delete(f"/v1/buildings/{building_id}/walks/{walk['id']}", headers=headers).status_code == 204
    assert _count(client, WalkKeyframe) == 0 and _count(client, Image) == images_before
    _, walk = _run(client, headers, building_id, video=video, data={"learn": "propose"})
    # Only the first segment is listed: the others are skipped.
    response = client.post(
        f"/v1/buildings/{building_id}/walks/{walk['id']}/confirm",
        json={"segments": [{"index": 0, "tag": "place-0"}]},
        headers=headers,
    )
    assert response.status_code == 200, response.text
    result = response.json()["result"]
    assert {s["action"] for s in result["segments"][1:]} <= {"skip"}
    assert _count(client, Image) == images_before + result["stored"]
    listed = client.get(f"/v1/buildings/{building_id}/walks", headers=headers).json()["walks"]
    assert [w["state"] for w in listed] == ["stored"]


def test_cli_walk_against_a_server(settings_factory, admin_headers, walk_avi, tmp_path, capsys):
    video = tmp_path / "walk.avi"
    video.write_bytes(walk_avi)
    segments = tmp_path / "segments.json"
    segments.write_text(json.dumps([{"start_s": 0, "end_s": 5.5, "tag": "hall"}]))
    with live_server(settings_factory()) as (url, app):
        import httpx

        with httpx.Client(base_url=url, headers=admin_headers) as http:
            building_id = http.post("/v1/buildings", json={"name": "CLI Tower"}).json()["id"]
            http.put(f"/v1/buildings/{building_id}/graph", json=graph_for(["hall", "lift"])).raise_for_status()
        remote = ["--url", url, "--token", ADMIN_TOKEN]
        assert (
            cli_main(
                ["walk", str(video), "--building", "CLI Tower", "--tag", "lift", "--segments", str(segments), *remote]
            )
            == 0
        )
        result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert result["frames_seen"] == 22 and result["segments"][0]["tag"] == "hall"
        assert result["outside_segments"]["tag"] == "lift"
        assert cli_main(["walk", str(video), "--building", str(building_id), "--tag", "roof", *remote]) == 2
        assert "roof" in capsys.readouterr().err
        assert cli_main(["walk", str(video), "--building", "CLI Tower", "--propose", *remote]) == 2
        assert "409" in capsys.readouterr().err


def test_deep_segments_and_more_files_than_the_parser_takes_are_refused_by_name(app_client, admin_headers):
    building_id = _building(app_client, admin_headers)
    still = scenes.encode_jpeg(scenes.place_texture(2, (64, 48)))
    deep = _post_walk(
        app_client, admin_headers, building_id, files=[("a.jpg", still)], data={"segments": "[" * 5000 + "]" * 5000}
    )
    assert deep.status_code == 422 and "nested too deeply" in deep.json()["detail"]
    # More parts than the multipart parser accepts (1000), below walk_max_frames (1200).
    many = _post_walk(
        app_client, admin_headers, building_id, files=[(f"{i}.jpg", still) for i in range(1001)], data={"tag": "hall"}
    )
    assert many.status_code == 413 and "at most 1000 files" in many.json()["detail"]
    assert _count(app_client, Walk) == 0


def test_two_confirms_at_once_store_once_and_the_second_is_a_409(learning_building, tmp_path):
    # Both used to read "proposed" before either committed; the second then added the same
    # new place again and failed on its unique tag with a 500.
    import threading

    client, building_id, info = learning_building
    job, walk = _run(
        client, info.headers, building_id, video=_known_then_unseen(info, tmp_path), data={"learn": "propose"}
    )
    assert job["state"] == "succeeded", job
    new_place = {"tag": "place-new", "name": "New place", "connect_to": [{"tag": "place-0", "steps": 7}]}
    decisions = [
        {"index": s["index"], "new_place": new_place} if i == 0 else {"index": s["index"], "skip": True}
        for i, s in enumerate(walk["proposal"]["segments"])
    ]
    url = f"/v1/buildings/{building_id}/walks/{walk['id']}/confirm"
    barrier, statuses = threading.Barrier(2), []

    def confirm() -> None:
        barrier.wait()
        statuses.append(client.post(url, json={"segments": decisions}, headers=info.headers).status_code)

    threads = [threading.Thread(target=confirm) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(statuses) == [200, 409]
    nodes = client.get(f"/v1/buildings/{building_id}/graph", headers=info.headers).json()["nodes"]
    assert [n["tag"] for n in nodes].count("place-new") == 1


def test_two_deletes_of_one_walk_at_once_answer_204_and_404(settings_factory, admin_headers):
    import httpx

    from tests.utils.live import at_once, live_server

    frames = [
        ("files", (f"{i}.jpg", scenes.encode_jpeg(view), "image/jpeg"))
        for i, view in enumerate(scenes.sequence(scenes.place_texture(3), 70, 3))
    ]
    with live_server(settings_factory()) as (url, _app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id = admin.post("/v1/buildings", json={"name": "Walked"}, headers=admin_headers).json()["id"]
        admin.put(
            f"/v1/buildings/{building_id}/graph", json={"nodes": [{"tag": "a", "name": "A"}]}, headers=admin_headers
        )
        created = admin.post(
            f"/v1/buildings/{building_id}/walks", files=frames, data={"tag": "a"}, headers=admin_headers
        )
        assert created.status_code == 202, created.text
        assert wait_for_job(admin, created.json()["job_id"], admin_headers)["state"] == "succeeded"
        walk_id = created.json()["walk_id"]
        answers = at_once(
            url, 2, lambda client: client.delete(f"/v1/buildings/{building_id}/walks/{walk_id}", headers=admin_headers)
        )
    assert sorted(a.status_code for a in answers) == [204, 404], [a.text for a in answers]


# ---------------------------------------------------------------- odometry: edges, turns and layout


def _graph_version(client, building_id: int) -> int:
    from app.models import Building

    with client.app.state.session_factory() as session:
        return int(session.get(Building, building_id).graph_version)


def _corridor_building(client, headers, walk, places) -> int:
    """A building whose places (no coordinates, no edges) are mapped from rendered views of
    the corridor at each place, trained."""
    from bench.corridor_world import render_frame

    building_id = client.post("/v1/buildings", json={"name": "Corridor Tower"}, headers=headers).json()["id"]
    nodes = [{"tag": p.tag, "name": p.tag.title(), "floor": 0} for p in places]
    assert client.put(f"/v1/buildings/{building_id}/graph", json={"nodes": nodes}, headers=headers).status_code == 200
    for place in places:
        t = walk.time_at(place.at_m)
        views = []
        for i, (dt, dyaw) in enumerate([(-0.4, 0.0), (0.0, 8.0), (0.0, -8.0), (0.4, 0.0)]):
            position, yaw, pitch, roll, height = walk.pose_at(min(max(t + dt, 0.0), walk.duration_s))
            frame = render_frame(walk.corridor, position, yaw + dyaw, pitch, roll, height, (480, 360))
            views.append(("files", (f"{place.tag}-{i}.jpg", scenes.encode_jpeg(frame), "image/jpeg")))
        response = client.post(
            f"/v1/buildings/{building_id}/images", files=views, data={"tag": place.tag}, headers=headers
        )
        assert response.status_code == 201, response.text
    response = client.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 100}, headers=headers)
    assert response.status_code == 202, response.text
    assert wait_for_job(client, response.json()["job_id"], headers)["state"] == "succeeded"
    return building_id


def test_a_walk_round_a_corner_proposes_edges_and_a_layout_that_give_routes_their_turns(
    settings_factory, make_client, admin_headers, tmp_path, monkeypatch
):
    """Filmed walk -> proposal -> confirm -> /route says which way to turn, with no step
    count or coordinate typed by hand: the mapper stands a moment at each place of an
    L-shaped corridor (north 8 m, then west 7 m) and gives the pedometer's count."""
    from bench.corridor_world import Corridor, Place, Stop, Walk, render_walk

    corridor = Corridor([(0.0, 0.0), (0.0, 8.0), (-7.0, 8.0)], seed=21)
    places = [Place("entrance", 0.0), Place("corner", 8.0), Place("office", corridor.length)]
    walk = Walk(corridor, stops=(Stop(0.0, 2.0, 0.0), Stop(8.0, 2.0, 0.0)), seed=8)
    _, frames = render_walk(walk, 4.0, (480, 360))
    video = write_video(tmp_path / "corner.avi", frames, fps=4.0).read_bytes()
    steps = round(corridor.length / 0.7)  # 21 steps of 0.7 m
    monkeypatch.setattr(walks, "KEYFRAMES", replace(walks.KEYFRAMES, threshold=0.1))
    with make_client(settings_factory()) as client:
        building_id = _corridor_building(client, admin_headers, Walk(corridor, seed=9), places)
        version = _graph_version(client, building_id)
        job, proposed = _run(
            client, admin_headers, building_id, video=video, data={"learn": "propose", "steps": str(steps)}
        )
        assert job["state"] == "succeeded", job
        assert proposed["state"] == "proposed"
        path, edges, layout = proposed["path"], proposed["proposed_edges"], proposed["proposed_layout"]
        assert path["scale"] == "steps" and path["total_steps"] == pytest.approx(steps, abs=0.5)
        assert len(path["keyframes"]) == proposed["proposal"]["frames_kept"]
        matched = [s["tag"] for s in proposed["proposal"]["segments"] if s["matched"]]
        assert [t for i, t in enumerate(matched) if i == 0 or matched[i - 1] != t][:3] == [
            "entrance",
            "corner",
            "office",
        ], proposed["proposal"]["segments"]
        by_pair = {(e["from"], e["to"]): e for e in edges}
        first, second = by_pair[("entrance", "corner")], by_pair[("corner", "office")]
        assert second["turn"] == pytest.approx(90.0, abs=20.0)  # left at the corner
        assert first["steps"] + second["steps"] <= steps and first["steps"] > second["steps"] * 0.8
        assert {p["tag"] for p in layout if p["tag"]} == {"entrance", "corner", "office"}

        segments = [
            {"index": s["index"], "tag": s["tag"]} if s["matched"] else {"index": s["index"], "skip": True}
            for s in proposed["proposal"]["segments"]
        ]
        body = {"segments": segments, "edges": edges, "layout": [p for p in layout if p["tag"]]}
        url = f"/v1/buildings/{building_id}/walks/{proposed['id']}/confirm"
        bad = client.post(url, json={**body, "layout": [{"tag": "attic", "x": 0, "y": 0}]}, headers=admin_headers)
        assert bad.status_code == 422 and "attic" in bad.json()["detail"]
        bad = client.post(url, json={**body, "edges": [{**edges[0], "steps": 0}]}, headers=admin_headers)
        assert bad.status_code == 422 and "steps" in bad.json()["detail"]
        confirmed = client.post(url, json=body, headers=admin_headers)
        assert confirmed.status_code == 200, confirmed.text
        assert {e["action"] for e in confirmed.json()["result"]["edges"]} == {"added"}

        assert _graph_version(client, building_id) == version + 1
        graph = client.get(f"/v1/buildings/{building_id}/graph", headers=admin_headers).json()
        assert all(n["x"] is not None and n["y"] is not None for n in graph["nodes"])
        route = client.get(
            f"/v1/buildings/{building_id}/route", params={"from": "entrance", "to": "office"}, headers=admin_headers
        )
        assert route.status_code == 200, route.text
        instructions = route.json()["instructions"]
        assert instructions[1].startswith("Turn left, then walk about"), instructions


def test_odometry_options_are_checked_at_the_request(app_client, admin_headers, walk_avi):
    building_id = _building(app_client, admin_headers)
    cases = [
        ({"tag": "hall", "steps": "30"}, "learn=propose"),
        ({"learn": "propose", "steps": "0"}, "steps"),
        ({"learn": "propose", "step_length_m": "9"}, "step_length_m"),
        ({"learn": "propose", "fov_degrees": "5"}, "fov_degrees"),
    ]
    for data, words in cases:
        response = _post_walk(app_client, admin_headers, building_id, video=walk_avi, data=data)
        assert response.status_code == 422, response.text
        assert words in response.json()["detail"], response.json()
    assert _count(app_client, Walk) == 0
