"""Journeys over HTTP against the real app, on a synthetic trained building."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from sqlalchemy import text

from app.db import create_engine_from_url
from app.navigation.journey import DEFAULT_CONFIG, standstill_weight
from app.services.journeys import ASK_FLOOR
from tests.conftest import build_trained
from tests.utils import scenes


def _jpeg(image: np.ndarray) -> tuple[str, bytes, str]:
    return ("q.jpg", scenes.encode_jpeg(image), "image/jpeg")


def _graph() -> dict:
    """The trained places place-0 -10- place-1 -11- place-2 on floor 0, a side room off
    place-1, and two rooms up an elevator from place-1 on floor 1."""
    nodes = [{"tag": f"place-{i}", "name": f"Place {i}", "floor": 0} for i in range(3)]
    nodes += [
        {"tag": "side", "name": "Side room", "floor": 0},
        {"tag": "up-1", "name": "Upper hall", "floor": 1},
        {"tag": "up-2", "name": "Upper office", "floor": 1},
    ]
    edges = [
        {"from": "place-0", "to": "place-1", "steps": 10},
        {"from": "place-1", "to": "place-2", "steps": 11},
        {"from": "place-1", "to": "side", "steps": 30},
        {"from": "place-1", "to": "up-1", "steps": 3, "via": "elevator"},
        {"from": "up-1", "to": "up-2", "steps": 40},
    ]
    return {"nodes": nodes, "edges": edges}


@pytest.fixture
def journey_building(app_client, admin_headers):
    building_id, info = build_trained(app_client, admin_headers)
    response = app_client.put(f"/v1/buildings/{building_id}/graph", json=_graph(), headers=admin_headers)
    assert response.status_code == 200, response.text
    return app_client, building_id, info


def _start(client, building_id, **body) -> dict:
    response = client.post(f"/v1/buildings/{building_id}/journeys", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def _observe(client, building_id, journey_id, files=None, **data):
    return client.post(f"/v1/buildings/{building_id}/journeys/{journey_id}/observations", data=data, files=files)


def test_a_journey_starts_with_its_route_and_follows_the_steps(journey_building):
    client, building_id, info = journey_building
    started = _start(client, building_id, start="place-0", destination="Place 2")
    assert len(started["id"]) >= 32 and started["state"] == "active"
    assert (started["status"], started["tag"], started["confidence"]) == ("localized", "place-0", 1.0)
    assert [leg["to"] for leg in started["route"]["legs"]] == ["place-1", "place-2"]
    assert started["candidates"][0] == {"tag": "place-0", "name": "Place 0", "probability": 1.0}
    assert started["expires_at"]

    walked = _observe(client, building_id, started["id"], steps="10")
    assert walked.status_code == 200, walked.text
    # Ten steps from place-0 most likely reach place-1, but not surely enough to say "localized" (0.9).
    ahead = walked.json()
    assert (ahead["status"], ahead["tag"]) == ("uncertain", "place-1") and ahead["route"] is None
    assert 0.5 < ahead["confidence"] == ahead["candidates"][0]["probability"] < 0.9
    # A photo there settles it.
    query, _ = scenes.view(info.textures["place-1"], seed=5)
    body = _observe(client, building_id, started["id"], files={"image": _jpeg(query)}).json()
    assert (body["status"], body["tag"]) == ("localized", "place-1")
    assert body["confidence"] == body["candidates"][0]["probability"] >= 0.9
    assert body["route"]["from"] == "place-1" and body["route"]["total_steps"] == 11
    assert body["next_instruction"] == body["route"]["instructions"][0]
    assert not body["off_route"] and not body["rerouted"] and not body["arrived"]
    assert ahead["evidence"]["motion"]["steps"] == 10 and ahead["evidence"]["photo"] is None
    assert body["evidence"]["photo"]["used"] and body["evidence"]["motion"]["steps"] is None

    # 11 steps on to place-2 counted 10 % over: place-0 is as far back, and steps alone cannot tell.
    either = _observe(client, building_id, started["id"], steps="12").json()
    assert either["status"] == "uncertain" and not either["arrived"]
    assert {c["tag"] for c in either["candidates"][:2]} == {"place-0", "place-2"}
    assert either["advice"]
    there = _observe(client, building_id, started["id"], at="place-2").json()
    assert there["tag"] == "place-2" and there["arrived"] and there["state"] == "arrived"
    assert "arrived" in there["next_instruction"]

    state = client.get(f"/v1/buildings/{building_id}/journeys/{started['id']}").json()
    assert state["observations"] == 4 and state["steps"] == 22 and state["photos"] == 1
    assert state["last_answer"]["tag"] == "place-2"


def test_a_photo_places_the_user_with_the_confidence_of_localize(journey_building):
    client, building_id, info = journey_building
    journey = _start(client, building_id, destination="place-2")
    assert journey["status"] != "localized" and journey["route"] is None
    query, _ = scenes.view(info.textures["place-1"], seed=777)
    alone = client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}).json()
    response = _observe(client, building_id, journey["id"], files={"image": _jpeg(query)})
    assert response.status_code == 200, response.text
    body = response.json()
    assert (body["status"], body["tag"]) == ("localized", "place-1")
    assert body["evidence"]["photo"]["used"] and body["evidence"]["photo"]["tag"] == "place-1"
    # From no idea, the belief gives the photo's place about the photo's own confidence.
    assert body["confidence"] == pytest.approx(min(alone["confidence"], 0.99), abs=0.05)
    assert body["photo"]["problems"] == [] and body["route"]["to"] == "place-2"
    assert {"decode", "features", "filter", "total"} <= set(body["timings_ms"])
    # A photo from elsewhere after that does not throw the user off the place.
    elsewhere, _ = scenes.view(scenes.place_texture(99_999), seed=3)
    after = _observe(client, building_id, journey["id"], files={"image": _jpeg(elsewhere)}).json()
    assert after["evidence"]["photo"]["status"] == "not_found"
    assert after["candidates"][0]["tag"] == "place-1"


def test_photos_from_one_spot_are_counted_until_the_user_walks_on(journey_building):
    client, building_id, info = journey_building
    journey = _start(client, building_id, start="place-1")
    query, _ = scenes.view(info.textures["place-1"], seed=31)
    seen = []
    for data in ({}, {}, {"floor": "0"}, {"steps": "2"}):
        body = _observe(client, building_id, journey["id"], files={"image": _jpeg(query)}, **data).json()
        seen.append((body["evidence"]["photos_here"], body["evidence"]["photo"]["weight"]))
    # Saying the floor is no move; two steps are, and the next photo counts in full again.
    assert [k for k, _ in seen] == [1, 2, 3, 1]
    assert [w for _, w in seen] == pytest.approx([standstill_weight(k, DEFAULT_CONFIG) for k in (1, 2, 3, 1)], abs=1e-4)
    moved = _observe(client, building_id, journey["id"], steps="3").json()
    assert moved["evidence"]["photos_here"] == 0 and moved["evidence"]["photo"] is None


def test_leaving_the_route_says_so_and_gives_the_new_route(journey_building):
    client, building_id, _ = journey_building
    journey = _start(client, building_id, start="place-0", destination="place-2")
    body = _observe(client, building_id, journey["id"], at="side").json()
    assert (body["tag"], body["confidence"]) == ("side", 1.0)
    assert body["off_route"] and body["rerouted"]
    assert [leg["to"] for leg in body["route"]["legs"]] == ["place-1", "place-2"]
    # Back on the new route: no longer off it.
    back = _observe(client, building_id, journey["id"], at="place-1").json()
    assert not back["off_route"] and not back["rerouted"]


def test_a_doubt_between_floors_asks_for_the_floor_and_the_answer_settles_it(journey_building):
    client, building_id, _ = journey_building
    journey = _start(client, building_id, start="place-1")
    body = _observe(client, building_id, journey["id"], floor_change="1").json()
    assert body["tag"] in ("up-1", "up-2") and body["floor"] == 1
    lost = _start(client, building_id)
    assert lost["advice"] == ASK_FLOOR
    upstairs = _observe(client, building_id, lost["id"], floor="1").json()
    assert {c["tag"] for c in upstairs["candidates"]} == {"up-1", "up-2"}


def test_two_observations_at_once_are_serialized_or_refused_never_mixed(journey_building):
    client, building_id, info = journey_building
    journey = _start(client, building_id, start="place-0")
    query, _ = scenes.view(info.textures["place-1"], seed=12)

    def send(_: int):
        return _observe(client, building_id, journey["id"], files={"image": _jpeg(query)}, steps="10")

    with ThreadPoolExecutor(max_workers=2) as pool:
        responses = list(pool.map(send, range(2)))
    codes = sorted(r.status_code for r in responses)
    assert codes in ([200, 200], [200, 409]), [r.text for r in responses]
    if 409 in codes:
        assert next(r for r in responses if r.status_code == 409).json()["error"] == "conflict"
    state = client.get(f"/v1/buildings/{building_id}/journeys/{journey['id']}").json()
    assert state["observations"] == codes.count(200) and state["steps"] == 10 * codes.count(200)
    total = sum(c["probability"] for c in state["last_answer"]["candidates"]) + state["last_answer"]["unmapped"]
    assert total <= 1.0 + 1e-3


def test_an_ended_or_unknown_journey_is_gone(journey_building):
    client, building_id, _ = journey_building
    journey = _start(client, building_id, start="place-0")
    path = f"/v1/buildings/{building_id}/journeys/{journey['id']}"
    assert client.delete(path).status_code == 204
    assert client.get(path).status_code == 404
    assert client.delete(path).status_code == 404
    assert _observe(client, building_id, journey["id"], steps="3").status_code == 404
    assert client.get(f"/v1/buildings/{building_id}/journeys/not-a-journey").json()["error"] == "not_found"
    other = client.post("/v1/buildings", json={"name": "Elsewhere"}, headers={"Authorization": "Bearer test-admin"})
    kept = _start(client, building_id)
    if other.status_code == 201:  # another building's id does not open this building's journey
        assert client.get(f"/v1/buildings/{other.json()['id']}/journeys/{kept['id']}").status_code == 404


@pytest.mark.parametrize(
    "data, field",
    [
        ({"steps": "-1"}, "steps"),
        ({"steps": "many"}, "steps"),
        ({"steps": "1000000"}, "steps"),
        ({"floor_change": "1000"}, "floor_change"),
        ({"floor_change": "-1000"}, "floor_change"),
        ({"floor_change": "1.5"}, "floor_change"),
        ({"heading": "NaN"}, "heading"),
        ({"heading": "-inf"}, "heading"),
        ({"floor": "nan"}, "floor"),
        ({"floor_change": "3"}, "floor_change"),  # the building spans one floor
        ({"heading": "nan"}, "heading"),
        ({"heading": "inf"}, "heading"),
        ({"floor": "7"}, "floor"),
        ({"at": "nowhere at all"}, "at"),
        ({}, "at least one"),
    ],
)
def test_bad_values_get_a_422_naming_the_field(journey_building, data, field):
    client, building_id, _ = journey_building
    journey = _start(client, building_id, start="place-0")
    response = _observe(client, building_id, journey["id"], **data)
    assert response.status_code == 422, response.text
    assert field in response.json()["detail"]
    state = client.get(f"/v1/buildings/{building_id}/journeys/{journey['id']}").json()
    assert state["observations"] == 0


def test_a_bad_start_or_destination_is_a_422(journey_building):
    client, building_id, _ = journey_building
    path = f"/v1/buildings/{building_id}/journeys"
    moon = client.post(path, json={"destination": "the moon"})
    assert (moon.status_code, moon.json()["error"]) == (422, "unknown_destination")
    assert moon.json()["detail"].startswith("destination: ")
    start = client.post(path, json={"start": "zzz"})
    assert (start.status_code, start.json()["error"]) == (422, "unknown_place")
    assert start.json()["detail"].startswith("start: ")
    assert client.post(path, json={"floor": 9}).status_code == 422
    assert client.post(path, json={"colour": "red"}).status_code == 422
    assert client.post("/v1/buildings/999/journeys", json={}).status_code == 404


def test_a_journey_expires_and_is_deleted(settings_factory, make_client, admin_headers):
    settings = settings_factory(journey_ttl_s=0.5)
    with make_client(settings) as client:
        building_id = client.post("/v1/buildings", json={"name": "Tiny"}, headers=admin_headers).json()["id"]
        graph = {"nodes": [{"tag": "a", "name": "A", "floor": 0}, {"tag": "b", "name": "B", "floor": 0}]}
        graph["edges"] = [{"from": "a", "to": "b", "steps": 5}]
        assert client.put(f"/v1/buildings/{building_id}/graph", json=graph, headers=admin_headers).status_code == 200
        old = _start(client, building_id, start="a")
        time.sleep(0.6)
        assert client.get(f"/v1/buildings/{building_id}/journeys/{old['id']}").status_code == 404
        assert _observe(client, building_id, old["id"], steps="5").status_code == 404
        _start(client, building_id)  # a new journey sweeps the expired ones away
    engine = create_engine_from_url(settings.database_url)
    with engine.connect() as connection:
        ids = [row[0] for row in connection.execute(text("SELECT id FROM journeys"))]
    engine.dispose()
    assert old["id"] not in ids and len(ids) == 1


def test_journeys_take_the_client_token_not_the_admin_one(settings_factory, make_client, admin_headers):
    with make_client(settings_factory(client_token="phone-token")) as client:
        building_id = client.post("/v1/buildings", json={"name": "Tokened"}, headers=admin_headers).json()["id"]
        graph = {"nodes": [{"tag": "a", "name": "A"}], "edges": []}
        assert client.put(f"/v1/buildings/{building_id}/graph", json=graph, headers=admin_headers).status_code == 200
        path = f"/v1/buildings/{building_id}/journeys"
        assert client.post(path, json={}).status_code == 401
        phone = {"Authorization": "Bearer phone-token"}
        created = client.post(path, json={"start": "a"}, headers=phone)
        assert created.status_code == 201, created.text
        journey_id = created.json()["id"]
        assert client.get(f"{path}/{journey_id}").status_code == 401
        observed = client.post(f"{path}/{journey_id}/observations", data={"steps": "0"}, headers=phone)
        assert observed.status_code == 200, observed.text
        assert client.delete(f"{path}/{journey_id}", headers=phone).status_code == 204


def test_an_observation_with_a_photo_costs_a_localize_of_the_rate_and_one_without_costs_nothing(
    settings_factory, make_client, admin_headers
):
    # Two localizes a client may burst, and no refill worth speaking of during the test.
    with make_client(settings_factory(localize_rate_per_minute=0.01, localize_rate_burst=2)) as client:
        building_id, info = build_trained(client, admin_headers)
        assert client.put(f"/v1/buildings/{building_id}/graph", json=_graph(), headers=admin_headers).status_code == 200
        journey = _start(client, building_id, start="place-0")
        for _ in range(5):  # motion alone never touches the photo budget
            assert _observe(client, building_id, journey["id"], steps="1").status_code == 200
        query, _ = scenes.view(info.textures["place-1"], seed=41)
        assert _observe(client, building_id, journey["id"], files={"image": _jpeg(query)}).status_code == 200
        localized = client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)})
        assert localized.status_code == 200, localized.text
        # The budget is spent, by an observation and a localize alike.
        refused = _observe(client, building_id, journey["id"], files={"image": _jpeg(query)}, steps="3")
        assert refused.status_code == 429 and refused.json()["error"] == "rate_limited"
        assert int(refused.headers["Retry-After"]) >= 1
        assert client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(query)}).status_code == 429
        # The refused observation was not applied; one without a photo still is.
        assert client.get(f"/v1/buildings/{building_id}/journeys/{journey['id']}").json()["observations"] == 6
        assert _observe(client, building_id, journey["id"], steps="3").status_code == 200


def test_a_ride_lands_at_the_lift_and_a_climb_counted_in_steps_moves_one_floor(app_client, admin_headers):
    client = app_client
    building_id = client.post("/v1/buildings", json={"name": "Lifts"}, headers=admin_headers).json()["id"]
    nodes, edges = [], []
    for f in range(10):
        nodes += [
            {"tag": f"{kind}-{f}", "name": f"Floor {f} {kind}", "floor": f} for kind in ("lift", "stairs", "hall")
        ]
        edges += [
            {"from": f"hall-{f}", "to": f"lift-{f}", "steps": 9},
            {"from": f"hall-{f}", "to": f"stairs-{f}", "steps": 14},
        ]
        if f:
            edges += [
                {"from": f"lift-{f - 1}", "to": f"lift-{f}", "steps": 4, "via": "elevator"},
                {"from": f"stairs-{f - 1}", "to": f"stairs-{f}", "steps": 22, "via": "stairs"},
            ]
    graph = {"nodes": nodes, "edges": edges}
    assert client.put(f"/v1/buildings/{building_id}/graph", json=graph, headers=admin_headers).status_code == 200
    # Nine floors down: the ride's length must not spread the user over the floor below.
    ride = _start(client, building_id, start="lift-9")
    body = _observe(client, building_id, ride["id"], floor_change="-9").json()
    assert (body["status"], body["tag"], body["floor"]) == ("localized", "lift-0", 0)
    assert body["confidence"] >= 0.95 and body["evidence"]["motion"]["floor_change"] == -9
    # Up one flight, the pedometer counting the flight's steps: floor 4, not floor 5.
    climb = _start(client, building_id, start="stairs-3")
    body = _observe(client, building_id, climb["id"], steps="22", floor_change="1").json()
    assert body["floor"] == 4 and body["tag"] == "stairs-4"
    assert all(c["tag"].endswith("-4") for c in body["candidates"])
