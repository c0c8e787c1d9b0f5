"""Localize's hints (floor, near) over HTTP against the real app, on a synthetic building
whose hallways on two floors look the same."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import wait_for_job
from tests.utils import scenes

#: The tag of each place, its floor, and the seed of its texture: the two hallways share one.
PLACES = {"hall-0": (0, 500), "hall-1": (1, 500), "room-0": (0, 501), "room-1": (1, 502)}


def _jpeg(image: np.ndarray) -> tuple[str, bytes, str]:
    return ("q.jpg", scenes.encode_jpeg(image), "image/jpeg")


def _graph() -> dict:
    nodes = [{"tag": tag, "name": tag.replace("-", " on floor ").title(), "floor": f} for tag, (f, _) in PLACES.items()]
    edges = [
        {"from": "hall-0", "to": "room-0", "steps": 10},
        {"from": "hall-1", "to": "room-1", "steps": 10},
        {"from": "hall-0", "to": "hall-1", "steps": 3, "via": "elevator"},
    ]
    return {"nodes": nodes, "edges": edges}


@pytest.fixture
def twin_floors(app_client, admin_headers):
    """(client, building_id, textures): trained on two views of each place, the hallways'
    from different spots of one texture."""
    client, headers = app_client, admin_headers
    building_id = client.post("/v1/buildings", json={"name": "Twin floors"}, headers=headers).json()["id"]
    assert client.put(f"/v1/buildings/{building_id}/graph", json=_graph(), headers=headers).status_code == 200
    textures = {tag: scenes.place_texture(seed) for tag, (_, seed) in PLACES.items()}
    for p, tag in enumerate(PLACES):
        files = [
            ("files", (f"{tag}-{i}.jpg", scenes.encode_jpeg(image), "image/jpeg"))
            for i, image in enumerate(scenes.sequence(textures[tag], 2000 * (p + 1), 2))
        ]
        data = {"tag": tag, "walk": f"walk-{p}", "order": "1"}
        response = client.post(f"/v1/buildings/{building_id}/images", files=files, data=data, headers=headers)
        assert response.status_code == 201, response.text
    response = client.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 50}, headers=headers)
    assert response.status_code == 202, response.text
    assert wait_for_job(client, response.json()["job_id"], headers)["state"] == "succeeded"
    return client, building_id, textures


def _localize(client, building_id, image: np.ndarray, **data):
    return client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(image)}, data=data)


def test_the_floor_settles_a_look_alike_that_the_photo_alone_cannot(twin_floors):
    client, building_id, textures = twin_floors
    query, _ = scenes.view(textures["hall-1"], seed=31)
    alone = _localize(client, building_id, query).json()
    # The photo alone cannot tell the two hallways apart: it must not be sure of either.
    assert alone["tag"] in ("hall-0", "hall-1", None)
    assert alone["status"] != "localized" and "hints" not in alone
    for floor, tag in (("1", "hall-1"), ("0", "hall-0")):
        response = _localize(client, building_id, query, floor=floor)
        assert response.status_code == 200, response.text
        body = response.json()
        # The other floor's hallway no longer competes: the confidence is the photo's against
        # its own floor. The status keeps the place's inlier floor, which the map's look-alikes
        # (the other hallway's walk, hidden at training) set above these views' inliers.
        assert (body["tag"], body["floor"]) == (tag, int(floor)) and body["status"] != "not_found"
        assert body["confidence"] >= 0.9 > alone["confidence"] + 0.3
        assert body["evidence"]["second_inliers"] < body["evidence"]["best_inliers"] / 4
        assert {c["tag"] for c in body["candidates"]} <= {tag, f"room-{floor}"}
        assert body["hints"]["floor"] == int(floor) and body["hints"]["places"] == 2
        assert body["hints"]["photo_alone"] == {k: alone[k] for k in ("status", "tag", "confidence")}
        assert body["hints"]["restricted"]


def test_near_allows_the_places_a_short_walk_away(twin_floors):
    client, building_id, textures = twin_floors
    query, _ = scenes.view(textures["hall-1"], seed=32)
    body = _localize(client, building_id, query, near="Room on floor 1").json()
    # The elevator is no walk: from room-1 only floor 1's places are near.
    assert (body["tag"], body["hints"]["near"], body["hints"]["places"]) == ("hall-1", "room-1", 2)
    assert body["confidence"] >= 0.9
    both = _localize(client, building_id, query, near="room-0", floor="0").json()
    assert (both["tag"], both["hints"]["places"]) == ("hall-0", 2) and both["confidence"] >= 0.9


def test_a_photo_of_a_place_the_hint_rules_out_is_not_placed_with_confidence(twin_floors):
    client, building_id, textures = twin_floors
    query, _ = scenes.view(textures["room-0"], seed=33)
    alone = _localize(client, building_id, query).json()
    assert (alone["status"], alone["tag"]) == ("localized", "room-0")
    # Agreeing hints leave the answer as it was.
    agreed = _localize(client, building_id, query, floor="0").json()
    assert (agreed["status"], agreed["tag"], agreed["confidence"]) == ("localized", "room-0", alone["confidence"])
    assert not agreed["hints"]["excluded"] and not agreed["hints"]["restricted"]
    # The user says floor 1, the photo shows floor 0's room: no place of floor 1 is said for sure.
    body = _localize(client, building_id, query, floor="1").json()
    assert body["status"] != "localized"
    assert body["tag"] in (None, "hall-1", "room-1")
    assert body["confidence"] <= round(1.0 - alone["confidence"], 4) + 1e-9
    assert body["hints"]["excluded"] and body["hints"]["photo_alone"]["tag"] == "room-0"
    assert "Room On Floor 0" in body["advice"] and "not where you said" in body["advice"]
    assert "route" not in body


def test_a_destination_is_routed_from_the_hinted_place(twin_floors):
    client, building_id, textures = twin_floors
    query, _ = scenes.view(textures["hall-1"], seed=34)
    body = _localize(client, building_id, query, floor="1", destination="room-1").json()
    assert body["tag"] == "hall-1" and body["route"]["from"] == "hall-1" and body["route"]["to"] == "room-1"


@pytest.mark.parametrize(
    "data, field, code",
    [
        ({"floor": "7"}, "floor", "invalid_input"),
        ({"floor": "nan"}, "floor", "invalid_request"),
        ({"floor": "1e9"}, "floor", "invalid_request"),
        ({"floor": str(10**30)}, "floor", "invalid_request"),
        ({"floor": "1.5"}, "floor", "invalid_request"),
        ({"near": "the moon"}, "near", "unknown_place"),
        ({"near": ""}, "near", None),
        ({"near": "room-0", "floor": "1"}, "near, floor", "unknown_place"),
        ({"floor": "1", "scorer": "fabmap"}, "floor, near", "invalid_input"),
    ],
)
def test_bad_hints_get_a_422_naming_the_field(twin_floors, data, field, code):
    client, building_id, textures = twin_floors
    query, _ = scenes.view(textures["hall-1"], seed=35)
    response = _localize(client, building_id, query, **data)
    if data.get("near") == "":
        # An empty form field is no hint at all.
        assert response.status_code == 200, response.text
        return
    assert response.status_code == 422, response.text
    body = response.json()
    assert field in body["detail"] or any(field in str(e.get("loc")) for e in body.get("errors") or [])
    if code is not None:
        assert body["error"] == code


def test_hints_apply_to_a_sequence_and_an_agreeing_answer_gets_its_route(twin_floors):
    client, building_id, textures = twin_floors
    views = [scenes.view(textures["hall-1"], seed=s)[0] for s in (36, 37)]
    files = [("images", _jpeg(v)) for v in views]
    body = client.post(f"/v1/buildings/{building_id}/localize", files=files, data={"floor": "1"}).json()
    assert body["tag"] == "hall-1" and body["evidence"]["views"] == 2 and body["hints"]["restricted"]
    assert {c["tag"] for c in body["candidates"]} <= {"hall-1", "room-1"}
    query, _ = scenes.view(textures["room-0"], seed=38)
    agreed = _localize(client, building_id, query, floor="0", destination="hall-0").json()
    assert (agreed["status"], agreed["tag"]) == ("localized", "room-0") and not agreed["hints"]["restricted"]
    assert (agreed["route"]["from"], agreed["route"]["to"]) == ("room-0", "hall-0")
