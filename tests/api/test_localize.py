"""Localize and route over HTTP against the real app, on synthetic trained buildings."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from app.vision import features, localizer, quality
from tests.conftest import build_trained, graph_for
from tests.utils import scenes


def _jpeg(image: np.ndarray) -> tuple[str, bytes, str]:
    return ("q.jpg", scenes.encode_jpeg(image), "image/jpeg")


def test_single_photo_is_localized_at_the_right_place(trained_building):
    client, building_id, info = trained_building
    query, _ = scenes.view(info.textures["place-1"], seed=777)
    response = client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["status"] == "localized"
    assert body["tag"] == "place-1"
    assert body["name"] == "Place 1" or body["name"]
    assert 0.8 <= body["confidence"] <= 1.0
    assert body["candidates"][0]["tag"] == "place-1"
    assert body["matches"][0]["tag"] == "place-1"
    assert body["matches"][0]["inliers"] >= 12
    assert body["index_version"] == 1
    assert set(body["tests"]["applied"]) == {"homography", "query_expansion", "graph"}
    assert {"decode", "features", "rank", "homography", "total"} <= set(body["timings_ms"])


def test_a_phone_photo_held_upright_is_localized_through_its_exif_orientation(trained_building):
    client, building_id, info = trained_building
    query, _ = scenes.view(info.textures["place-1"], seed=778)
    # The sensor's pixels are the view turned a quarter counter-clockwise; EXIF 6 says to
    # turn them back clockwise for display.
    stored = scenes.encode_jpeg(np.ascontiguousarray(np.rot90(query, 1)))
    path = f"/v1/buildings/{building_id}/localize"
    tagged = client.post(path, files={"image": ("q.jpg", scenes.with_exif_orientation(stored, 6), "image/jpeg")})
    assert tagged.status_code == 200, tagged.text
    assert (tagged.json()["status"], tagged.json()["tag"]) == ("localized", "place-1")
    # Without the tag the same pixels are a view on its side, which upright SIFT cannot place.
    untagged = client.post(path, files={"image": ("q.jpg", stored, "image/jpeg")}).json()
    assert untagged["status"] != "localized"


def test_photo_from_elsewhere_is_not_found(trained_building):
    client, building_id, _ = trained_building
    elsewhere, _ = scenes.view(scenes.place_texture(99_999), seed=3)
    body = client.post(f"/v1/buildings/{building_id}/localize", files={"images": _jpeg(elsewhere)}).json()
    assert body["status"] == "not_found"
    assert body["tag"] is None and body["floor"] is None
    assert "route" not in body


def test_blank_photo_is_not_found_rather_than_an_error(trained_building):
    client, building_id, _ = trained_building
    blank = np.full((480, 640), 128, np.uint8)
    response = client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(blank)})
    assert response.status_code == 200
    assert response.json()["status"] == "not_found"
    assert response.json()["photo"]["problems"] == ["little_detail"]
    assert "too little detail" in response.json()["advice"]


@pytest.mark.parametrize(
    "scorer, tests", [("tfidf", None), ("tfidf", "query_expansion,graph"), ("fabmap", None), ("fabmap", "graph")]
)
def test_every_applied_test_reports_and_only_tests_that_ran_are_applied(trained_building, scorer, tests):
    # A blank photo verifies nothing: query expansion and the graph vote wrote no report,
    # though "applied" listed them; with FAB-MAP they never run, and "applied" said they did.
    client, building_id, info = trained_building
    query, _ = scenes.view(info.textures["place-0"], seed=14)
    for photo in (np.full((480, 640), 128, np.uint8), query):
        data = {"scorer": scorer, **({"tests": tests} if tests else {})}
        body = client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(photo)}, data=data).json()
        applied = body["tests"]["applied"]
        assert all(test in body["tests"] for test in applied), body["tests"]
        if scorer == "fabmap":
            assert not {"query_expansion", "graph"} & set(applied), applied


def test_a_photo_that_is_not_placed_says_what_was_wrong_with_it(trained_building):
    client, building_id, info = trained_building
    path = f"/v1/buildings/{building_id}/localize"
    query, _ = scenes.view(info.textures["place-1"], seed=779)
    good = client.post(path, files={"image": _jpeg(query)}).json()
    assert (good["status"], good["photo"]["problems"], good["advice"]) == ("localized", [], None)
    assert good["photo"]["keypoints"] == good["keypoints"][0]

    # The same view with a finger over the lens, and taken while walking on.
    covered = np.clip(query.astype(np.float32) * 0.05 + 3, 0, 255).astype(np.uint8)
    dark = client.post(path, files={"image": _jpeg(covered)}).json()
    assert dark["status"] != "localized"
    assert (
        dark["photo"]["problems"] == ["dark"] and dark["photo"]["brightness"] < quality.QualityConfig().min_brightness
    )
    assert dark["advice"].startswith("The photo is too dark.")
    blurred = client.post(path, files={"image": _jpeg(cv2.GaussianBlur(query, (0, 0), 12))}).json()
    assert blurred["status"] != "localized"
    assert blurred["photo"]["problems"] == ["blurred"] and blurred["photo"]["blur"] >= quality.QualityConfig().max_blur
    assert blurred["advice"].startswith("The photo is blurred.")
    # Blurred less, by the blur effect still a sharp photo, but its finest scale is gone.
    config = quality.QualityConfig()
    assert good["photo"]["fine_detail"] >= config.min_fine_detail
    soft = client.post(path, files={"image": _jpeg(cv2.GaussianBlur(query, (0, 0), 1.5))}).json()
    assert soft["photo"]["blur"] < config.max_blur and soft["photo"]["fine_detail"] < config.min_fine_detail
    assert soft["photo"]["problems"] == ["blurred"]
    assert soft["advice"] == (quality.ADVICE["blurred"] if soft["status"] != "localized" else None)
    # A small photo is upscaled to be described, and its finest scale is then the interpolation's.
    small = client.post(
        path, files={"image": _jpeg(cv2.resize(query, (320, 240), interpolation=cv2.INTER_AREA))}
    ).json()
    assert small["photo"]["fine_detail"] is None and "blurred" not in small["photo"]["problems"]


def test_sequence_of_photos_uses_the_sequence_test(trained_building):
    client, building_id, info = trained_building
    views = scenes.sequence(info.textures["place-2"], seed=4242, n=3)
    files = [("images", _jpeg(v)) for v in views]
    body = client.post(f"/v1/buildings/{building_id}/localize", files=files).json()
    assert body["tag"] == "place-2"
    assert body["tests"]["sequence"]["views"] == 3
    assert body["tests"]["sequence"]["path"][0] == "place-2"
    assert len(body["keypoints"]) == 3


def test_a_sequences_candidates_rank_by_every_views_evidence(trained_building):
    # The current photo saw nothing; the earlier one is place-1. The answer is place-1, and
    # its candidate score was the current view's share: 0.0.
    client, building_id, info = trained_building
    blank = _jpeg(np.full((480, 640), 128, np.uint8))
    earlier, _ = scenes.view(info.textures["place-1"], seed=4343)
    body = client.post(
        f"/v1/buildings/{building_id}/localize", files=[("images", blank), ("images", _jpeg(earlier))]
    ).json()
    assert body["tag"] == "place-1", body
    candidates = body["candidates"]
    assert candidates[0]["tag"] == "place-1" and candidates[0]["score"] > 0.5, candidates
    assert [c["score"] for c in candidates] == sorted((c["score"] for c in candidates), reverse=True)
    assert sum(c["score"] for c in candidates) == pytest.approx(1.0, abs=1e-3)


def test_destination_adds_spoken_route(trained_building):
    client, building_id, info = trained_building
    query, _ = scenes.view(info.textures["place-0"], seed=11)
    body = client.post(
        f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}, data={"destination": "place-2"}
    ).json()
    assert body["status"] == "localized", body
    route = body["route"]
    assert route["from"] == "place-0" and route["to"] == "place-2"
    assert route["total_steps"] == sum(leg["steps"] for leg in route["legs"])
    assert route["instructions"][-1].startswith("You have arrived")


def test_requested_subset_of_tests(trained_building):
    client, building_id, info = trained_building
    query, _ = scenes.view(info.textures["place-0"], seed=12)
    body = client.post(
        f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}, data={"tests": "homography"}
    ).json()
    assert body["tests"]["applied"] == ["homography"]
    assert "query_expansion" not in body["tests"]
    body = client.post(
        f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}, data={"tests": "none"}
    ).json()
    assert body["tests"]["applied"] == []
    assert body["tag"] == "place-0"
    assert body["matches"][0]["inliers"] is None


def test_bad_requests_get_named_4xx(trained_building):
    client, building_id, info = trained_building
    query, _ = scenes.view(info.textures["place-0"], seed=13)
    url = f"/v1/buildings/{building_id}/localize"
    cases = [
        ({"files": {"image": ("x.jpg", b"not an image at all", "image/jpeg")}}, 422, "x.jpg"),
        ({"files": {"image": ("e.jpg", b"", "image/jpeg")}}, 422, "empty"),
        ({"files": [("images", _jpeg(query))] * 6}, 422, "at most 5"),
        ({"data": {"tests": "homography"}}, 422, "no image"),
        ({"files": {"image": _jpeg(query)}, "data": {"tests": "homography,telepathy"}}, 422, "telepathy"),
        ({"files": {"image": _jpeg(query)}, "data": {"scorer": "magic"}}, 422, "magic"),
        ({"files": {"image": _jpeg(query)}, "data": {"tests": ",, ,"}}, 422, "names no test"),
        ({"files": {"image": _jpeg(query)}, "data": {"tests": "none,graph"}}, 422, "'none' stands alone"),
        ({"files": {"image": _jpeg(query)}, "data": {"destination": "nowhere-at-all"}}, 422, "nowhere"),
        ({"files": {"image": _jpeg(query)}, "data": {"destination": "place"}}, 422, "matches"),
        ({"files": {"image": ("", b"\xff\xd8\xff", "image/jpeg")}}, 422, "give it a filename"),
        # Which of the two would be the current view is a guess.
        ({"files": [("images", _jpeg(query)), ("image", _jpeg(query))]}, 422, "not both"),
        # Over the multipart parser's 1 MB for a text field: once a bare 400.
        (
            {"files": {"image": _jpeg(query)}, "data": {"destination": "x" * (1024 * 1024 + 1)}},
            413,
            "destination, tests and tag take at most 200 characters",
        ),
    ]
    for kwargs, status, needle in cases:
        response = client.post(url, **kwargs)
        assert response.status_code == status, (kwargs.get("data"), response.text)
        assert needle in response.text, response.text
    ambiguous = client.post(url, files={"image": _jpeg(query)}, data={"destination": "place"}).json()
    assert {c["tag"] for c in ambiguous["candidates"]} == set(info.tags)
    missing = client.post("/v1/buildings/9999/localize", files={"image": _jpeg(query)})
    assert missing.status_code == 404


def test_untrained_building_gets_409(app_client, admin_headers):
    building_id = app_client.post("/v1/buildings", json={"name": "Empty"}, headers=admin_headers).json()["id"]
    photo = scenes.encode_jpeg(scenes.place_texture(1))
    response = app_client.post(f"/v1/buildings/{building_id}/localize", files={"image": ("a.jpg", photo, "image/jpeg")})
    assert response.status_code == 409
    assert response.json()["error"] == "not_trained"


def test_client_token_is_required_when_configured(settings_factory, make_client, admin_headers):
    from tests.conftest import build_trained

    settings = settings_factory(client_token="phone-secret")
    with make_client(settings) as client:
        building_id, info = build_trained(client, admin_headers)
        query, _ = scenes.view(info.textures["place-0"], seed=5)
        url = f"/v1/buildings/{building_id}/localize"
        assert client.post(url, files={"image": _jpeg(query)}).status_code == 401
        wrong = client.post(url, files={"image": _jpeg(query)}, headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401 and "nope" not in wrong.text
        ok = client.post(url, files={"image": _jpeg(query)}, headers={"Authorization": "Bearer phone-secret"})
        assert ok.status_code == 200


def test_route_endpoint(trained_building):
    client, building_id, info = trained_building
    response = client.get(f"/v1/buildings/{building_id}/route", params={"from": "place-0", "to": "PLACE-2"})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["from"] == "place-0" and body["to"] == "place-2"
    assert [leg["from"] for leg in body["legs"]][0] == "place-0"
    assert body["instructions"][-1].startswith("You have arrived")
    # "from" is resolved as "to" is: a name it does not match gets 422 with candidates.
    attic = client.get(f"/v1/buildings/{building_id}/route", params={"from": "attic", "to": "place-1"})
    assert attic.status_code == 422 and attic.json()["error"] == "unknown_place", attic.text
    named = client.get(f"/v1/buildings/{building_id}/route", params={"from": "Place 0", "to": "place-2"})
    assert named.status_code == 200 and named.json()["from"] == "place-0", named.text
    # "from" in another Unicode form (fullwidth, as some keyboards type it), which "to" took already.
    wide = client.get(f"/v1/buildings/{building_id}/route", params={"from": "\uff50lace-0", "to": "place-2"})
    assert wide.status_code == 200 and wide.json()["from"] == "place-0", wide.text
    bad = client.get(f"/v1/buildings/{building_id}/route", params={"from": "place-0", "to": "zzz"})
    assert bad.status_code == 422 and "candidates" in bad.json()


def test_routes_follow_a_replaced_graph_at_once(trained_building):
    """The server keeps the graph it read; a PUT, or a write to the database by another
    process (the CLI's local mode), must still show in the very next answer."""
    from app.db import session_scope
    from app.services import graph as graph_service

    client, building_id, info = trained_building
    url = f"/v1/buildings/{building_id}/route"
    nodes = [{"tag": tag, "name": tag.replace("-", " ").title(), "floor": 0} for tag in info.tags]

    def chain(steps: int) -> list[dict]:
        return [{"from": a, "to": b, "steps": steps} for a, b in zip(info.tags, info.tags[1:])]

    assert (
        client.put(
            f"/v1/buildings/{building_id}/graph", json={"nodes": nodes, "edges": chain(7)}, headers=info.headers
        ).status_code
        == 200
    )
    assert client.get(url, params={"from": "place-0", "to": "place-2"}).json()["total_steps"] == 14
    assert (
        client.put(
            f"/v1/buildings/{building_id}/graph", json={"nodes": nodes, "edges": chain(30)}, headers=info.headers
        ).status_code
        == 200
    )
    assert client.get(url, params={"from": "place-0", "to": "place-2"}).json()["total_steps"] == 60
    with session_scope(client.app.state.session_factory) as session:
        graph_service.replace_graph(
            session,
            building_id,
            [graph_service.NodeSpec(n["tag"], n["name"], 0) for n in nodes],
            [graph_service.EdgeSpec(e["from"], e["to"], 11) for e in chain(11)],
        )
    assert client.get(url, params={"from": "place-0", "to": "place-2"}).json()["total_steps"] == 22
    query, _ = scenes.view(info.textures["place-0"], seed=21)
    located = client.post(
        f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}, data={"destination": "place-2"}
    ).json()
    assert located["tag"] == "place-0" and located["route"]["total_steps"] == 22


def test_unreachable_destination_is_a_422_that_says_so(trained_building):
    client, building_id, info = trained_building
    nodes = [{"tag": tag, "name": tag.replace("-", " ").title(), "floor": 0} for tag in info.tags]
    assert (
        client.put(
            f"/v1/buildings/{building_id}/graph", json={"nodes": nodes, "edges": []}, headers=info.headers
        ).status_code
        == 200
    )
    response = client.get(f"/v1/buildings/{building_id}/route", params={"from": "place-0", "to": "place-2"})
    assert response.status_code == 422
    assert "not connected" in response.json()["detail"]
    query, _ = scenes.view(info.textures["place-0"], seed=21)
    located = client.post(
        f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}, data={"destination": "place-2"}
    )
    assert located.status_code == 422 and "not connected" in located.json()["detail"]
    # The user is still told where they are.
    answer = located.json()["localization"]
    assert answer["status"] == "localized" and answer["tag"] == "place-0" and "route" not in answer


# With a trailing slash the router's 307 reaches the route; it used to be taken for an
# admin mutation on the way (401 "admin token", and an audit row).
@pytest.mark.parametrize("slash", ["", "/"])
def test_localize_requests_are_not_written_to_the_audit_log(trained_building, slash):
    from sqlalchemy import func, select

    from app.models import AuditLog

    client, building_id, info = trained_building
    factory = client.app.state.session_factory
    with factory() as session:
        before = session.scalar(select(func.count(AuditLog.id)))
    query, _ = scenes.view(info.textures["place-1"], seed=31)
    response = client.post(f"/v1/buildings/{building_id}/localize{slash}", files={"image": _jpeg(query)})
    assert response.status_code == 200, response.text
    assert response.json()["tag"] == "place-1"
    with factory() as session:
        assert session.scalar(select(func.count(AuditLog.id))) == before


def test_fabmap_scorer_localizes_a_known_place_and_refuses_elsewhere(trained_building):
    client, building_id, info = trained_building
    url = f"/v1/buildings/{building_id}/localize"
    query, _ = scenes.view(info.textures["place-2"], seed=4321)
    body = client.post(url, files={"image": _jpeg(query)}, data={"scorer": "fabmap"}).json()
    assert body["scorer"] == "fabmap" and body["tests"]["fabmap"]["best"] == "place-2"
    assert body["confidence"] == round(body["tests"]["fabmap"]["probability"], 4) > 0.5
    # FAB-MAP's own rule: a place at posterior 0.9 or more, else not found.
    assert body["status"] == ("localized" if body["confidence"] >= 0.9 else "not_found")
    assert body["tag"] == ("place-2" if body["status"] == "localized" else None)
    assert body["matches"] and {m["tag"] for m in body["matches"]} == {"place-2"}
    elsewhere, _ = scenes.view(scenes.place_texture(99_999), seed=3)
    away = client.post(url, files={"image": _jpeg(elsewhere)}, data={"scorer": "fabmap"}).json()
    assert away["status"] == "not_found" and away["tag"] is None
    sequence = [("images", _jpeg(v)) for v in scenes.sequence(info.textures["place-0"], 2468, 3)]
    walked = client.post(url, files=sequence, data={"scorer": "fabmap"}).json()
    assert walked["tests"]["sequence"]["path"] == ["place-0"] * 3
    unknown = client.post(url, files={"image": _jpeg(query)}, data={"scorer": "bm25"})
    assert unknown.status_code == 422 and "fabmap" in unknown.json()["detail"]


def test_a_sequences_views_localized_in_parallel_answer_as_one_at_a_time(
    trained_building, settings_factory, make_client
):
    client, building_id, info = trained_building
    # Views of three places, so that any reordering of the per-view results shows.
    views = [
        scenes.view(info.textures[tag], seed=900 + i)[0] for i, tag in enumerate(("place-2", "place-1", "place-0"))
    ]
    files = [("images", _jpeg(v)) for v in views]
    parallel = client.post(f"/v1/buildings/{building_id}/localize", files=files).json()
    with make_client(settings_factory(cpu_workers=1)) as serial_client:
        serial = serial_client.post(f"/v1/buildings/{building_id}/localize", files=files).json()
    assert parallel["tests"]["sequence"]["view_tags"] == ["place-2", "place-1", "place-0"]
    parallel.pop("timings_ms"), serial.pop("timings_ms")
    assert parallel == serial


def test_a_photos_candidates_verified_on_threads_answer_as_on_one(trained_building, settings_factory, make_client):
    client, building_id, info = trained_building
    query, _ = scenes.view(info.textures["place-1"], seed=4242)
    url = f"/v1/buildings/{building_id}/localize"
    threaded = client.post(url, files={"image": _jpeg(query)}).json()  # the default: 2 workers
    assert threaded["status"] == "localized" and threaded["tag"] == "place-1"
    assert threaded["tests"]["homography"]["checked"] >= 3  # enough candidates to share out
    answers = []
    for workers in (1, 3):
        with make_client(settings_factory(cpu_workers=workers)) as other:
            answers.append(other.post(url, files={"image": _jpeg(query)}).json())
    for body in [threaded, *answers]:
        body.pop("timings_ms")
    assert answers == [threaded, threaded]


def test_a_sequence_with_bad_photos_names_the_first_in_order(trained_building, settings_factory, make_client):
    client, building_id, info = trained_building
    good, _ = scenes.view(info.textures["place-0"], seed=17)
    files = [
        ("images", ("one.jpg", scenes.encode_jpeg(good), "image/jpeg")),
        ("images", ("two.jpg", b"not a photo", "image/jpeg")),
        ("images", ("three.jpg", b"", "image/jpeg")),
    ]
    url = f"/v1/buildings/{building_id}/localize"
    answers = [client.post(url, files=files)]
    for workers in (1, 3):
        with make_client(settings_factory(cpu_workers=workers)) as other:
            answers.append(other.post(url, files=files))
    for response in answers:
        assert response.status_code == 422 and "two.jpg" in response.text and "three.jpg" not in response.text
    assert client.post(url, files=[files[0], files[0]]).status_code == 200  # and the server still answers


def test_an_inlier_floor_in_the_config_makes_a_confident_answer_uncertain(
    trained_building, settings_factory, make_client, monkeypatch
):
    client, building_id, info = trained_building
    query, _ = scenes.view(info.textures["place-1"], seed=777)
    body = client.post(
        f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}, data={"destination": "place-2"}
    ).json()
    assert body["status"] == "localized" and "route" in body
    evidence = body["evidence"]
    assert evidence["views"] == 1
    assert evidence["best_inliers"] == max(m["inliers"] for m in body["matches"] if m["tag"] == body["tag"])
    floor = int(evidence["best_inliers"]) + 1
    default = localizer.PRESETS["default"]
    strict_status = dataclasses.replace(default.status, localized_min_inliers=floor)
    monkeypatch.setitem(localizer.PRESETS, "default", dataclasses.replace(default, status=strict_status))
    with make_client(settings_factory()) as strict:
        again = strict.post(
            f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}, data={"destination": "place-2"}
        ).json()
    assert again["status"] == "uncertain"
    assert again["tag"] == body["tag"] and again["confidence"] == body["confidence"]
    assert "route" not in again  # directions only for a localized answer


def test_a_photo_keeps_at_most_the_servers_keypoint_cap(settings_factory, make_client, admin_headers):
    with make_client(settings_factory(query_max_keypoints=60)) as client:
        building_id, info = build_trained(client, admin_headers)
        query, _ = scenes.view(info.textures["place-1"], seed=777)
        body = client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}).json()
        fabmap = client.post(
            f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}, data={"scorer": "fabmap"}
        ).json()
    gray = cv2.imdecode(np.frombuffer(scenes.encode_jpeg(query), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert len(features.extract(gray)) > 60  # the cap, not the photo, limits the count
    assert 0 < body["keypoints"][0] <= 60
    assert body["tag"] == "place-1"
    assert fabmap["keypoints"][0] > 60  # FAB-MAP reads missing words as evidence: no cap


def _resized(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    shrink = size[0] < image.shape[1]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)


def test_a_reduced_photo_is_described_at_detections_like_the_maps_photos(trained_building):
    """A 320 px preview is under the size whose images go on the dense grid, but the map's
    photos were described at detections, so it is too: a grid descriptor matches none."""
    client, building_id, info = trained_building
    query, _ = scenes.view(info.textures["place-1"], seed=777)
    body = client.post(
        f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(_resized(query, (320, 240)))}
    ).json()
    assert body["tag"] == "place-1" and body["status"] == "localized", body
    assert body["matches"][0]["inliers"] >= 12


def test_a_large_photo_asked_of_a_map_of_tiny_frames_is_described_on_the_grid(app_client, admin_headers):
    building_id, info = build_trained(app_client, admin_headers, name="Tiny frames", image_size=(160, 120))
    query, _ = scenes.view(info.textures["place-1"], seed=777)
    for size in ((160, 120), (640, 480), (1280, 960)):
        body = app_client.post(
            f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(_resized(query, size))}
        ).json()
        assert body["tag"] == "place-1", (size, body)
        # Described at the size the map's frames were upscaled to, so every size gives the
        # same grid: 19 x 14 points of size 16 and 18 x 13 of size 32 in 480 x 360.
        assert body["keypoints"][0] == 19 * 14 + 18 * 13


def test_a_place_mapped_with_tiny_frames_among_photos_is_found(app_client, admin_headers):
    """Most of the map is 640 px photos, so training describes place-2's two 160x120
    frames at detections like them, and a tiny photo of place-2 (described so too) finds
    them; on the grid, as ingest stored them, no photo could."""
    building_id, info = build_trained(app_client, admin_headers, name="Mixed", sizes={"place-2": (160, 120)})
    assert info.job["result"]["n_images"] == 6
    query, _ = scenes.view(info.textures["place-2"], seed=777)
    body = app_client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}).json()
    assert body["tag"] == "place-2" and body["status"] != "not_found", body
    assert body["matches"][0]["tag"] == "place-2" and body["matches"][0]["inliers"] >= 12


def test_every_kind_of_answer_is_what_openapi_documents(trained_building):
    """The localize route renders its dict without validating it, so the model that
    /openapi.json documents (``app.schemas.localization``) is checked here against each
    kind of real answer."""
    import pydantic

    from app.schemas.localization import LocalizeAnswer, RouteOut

    client, building_id, info = trained_building
    url = f"/v1/buildings/{building_id}/localize"
    paths = client.get("/openapi.json").json()["paths"]
    documented = {
        path: paths[f"/v1/buildings/{{building_id}}/{path}"][method]["responses"]["200"]["content"]["application/json"][
            "schema"
        ]["$ref"]
        for path, method in (("localize", "post"), ("route", "get"))
    }
    assert documented == {"localize": "#/components/schemas/LocalizeAnswer", "route": "#/components/schemas/RouteOut"}
    query, _ = scenes.view(info.textures["place-1"], seed=778)
    elsewhere, _ = scenes.view(scenes.place_texture(99_998), seed=5)
    sequence = [("images", _jpeg(v)) for v in scenes.sequence(info.textures["place-2"], seed=4243, n=3)]
    answers = {
        "localized, with a route": client.post(url, files={"image": _jpeg(query)}, data={"destination": "place-2"}),
        "not found": client.post(url, files={"image": _jpeg(elsewhere)}),
        "a sequence": client.post(url, files=sequence),
        "no tests": client.post(url, files={"image": _jpeg(query)}, data={"tests": "none"}),
        "fabmap": client.post(url, files={"image": _jpeg(query)}, data={"scorer": "fabmap"}),
    }
    for kind, response in answers.items():
        assert response.status_code == 200, (kind, response.text)
        LocalizeAnswer.model_validate_json(response.content, strict=True)
    assert answers["localized, with a route"].json()["route"]["to"] == "place-2"
    assert answers["not found"].json()["status"] == "not_found"
    route = client.get(f"/v1/buildings/{building_id}/route", params={"from": "place-0", "to": "place-2"})
    RouteOut.model_validate_json(route.content, strict=True)
    # The model is not vacuous: an answer without its status, or with a status of its own, fails.
    body = answers["not found"].json()
    for broken in ({k: v for k, v in body.items() if k != "status"}, {**body, "status": "lost"}):
        with pytest.raises(pydantic.ValidationError):
            LocalizeAnswer.model_validate(broken)


def test_with_fabmap_and_no_sequence_test_the_other_photos_do_not_move_the_answer(trained_building):
    client, building_id, info = trained_building
    url = f"/v1/buildings/{building_id}/localize"
    query, _ = scenes.view(info.textures["place-2"], seed=21)
    blank = _jpeg(np.full((480, 640), 128, np.uint8))
    alone = client.post(url, files=[("images", _jpeg(query))], data={"scorer": "fabmap", "tests": "homography"}).json()
    with_blank = client.post(
        url, files=[("images", _jpeg(query)), ("images", blank)], data={"scorer": "fabmap", "tests": "homography"}
    ).json()
    assert (with_blank["status"], with_blank["tag"], with_blank["confidence"]) == (
        alone["status"],
        alone["tag"],
        alone["confidence"],
    )
    assert with_blank["confidence"] == round(with_blank["tests"]["fabmap"]["probability"], 4)


def test_a_place_dropped_from_the_graph_is_not_answered(trained_building):
    # The index keeps serving the deleted images of a place the new graph no longer has,
    # and answered "localized" at the bare tag, which a screen reader spoke; with a
    # destination it was a 404 once, then a 422 naming that tag as where the user is.
    client, building_id, info = trained_building
    for image_id in info.images["place-1"]:
        assert client.delete(f"/v1/buildings/{building_id}/images/{image_id}", headers=info.headers).status_code == 204
    assert (
        client.put(
            f"/v1/buildings/{building_id}/graph", json=graph_for(["place-0", "place-2"]), headers=info.headers
        ).status_code
        == 200
    )
    query, _ = scenes.view(info.textures["place-1"], seed=777)
    url = f"/v1/buildings/{building_id}/localize"
    body = client.post(url, files={"image": _jpeg(query)}).json()
    assert (body["status"], body["tag"], body["confidence"]) == ("not_found", None, 0.0), body
    assert all(c["tag"] in ("place-0", "place-2") for c in body["candidates"])
    response = client.post(url, files={"image": _jpeg(query)}, data={"destination": "place-2"})
    assert response.status_code == 200, response.text
    assert response.json()["status"] == "not_found" and "route" not in response.json()
