"""The phone's directory routes: the public building list and a building's places."""

from __future__ import annotations

from tests.conftest import build_trained


def test_the_directory_lists_buildings_by_name_with_their_state_only(app_client, admin_headers):
    trained_id, _ = build_trained(app_client, admin_headers, name="Tower B")
    empty_id = app_client.post("/v1/buildings", json={"name": "annex A"}, headers=admin_headers).json()["id"]
    response = app_client.get("/v1/directory")
    assert response.status_code == 200
    assert response.json() == {
        "buildings": [
            {"id": empty_id, "name": "annex A", "state": "none"},
            {"id": trained_id, "name": "Tower B", "state": "ready"},
        ]
    }


def test_places_come_by_floor_then_name(app_client, admin_headers):
    building_id = app_client.post("/v1/buildings", json={"name": "Annex"}, headers=admin_headers).json()["id"]
    graph = {
        "nodes": [
            {"tag": "f2/cafe", "name": "Cafe", "floor": 2},
            {"tag": "f1/lobby", "name": "Lobby", "floor": 1},
            {"tag": "f1/desk", "name": "desk", "floor": 1},
            {"tag": "roof", "name": "Roof"},
        ],
        "edges": [{"from": "f1/lobby", "to": "f2/cafe", "steps": 30}],
    }
    assert app_client.put(f"/v1/buildings/{building_id}/graph", json=graph, headers=admin_headers).status_code == 200
    body = app_client.get(f"/v1/buildings/{building_id}/places").json()
    assert body["building"] == {"id": building_id, "name": "Annex", "state": "none"}
    assert [p["tag"] for p in body["places"]] == ["f1/desk", "f1/lobby", "f2/cafe", "roof"]
    assert body["places"][0] == {"tag": "f1/desk", "name": "desk", "floor": 1}


def test_an_unknown_building_has_no_places(app_client):
    response = app_client.get("/v1/buildings/999/places")
    assert response.status_code == 404
    assert response.json()["error"] == "not_found"


def test_the_directory_asks_for_the_client_token_when_one_is_set(settings_factory, make_client, admin_headers):
    with make_client(settings_factory(client_token="phone-secret")) as client:
        building_id = client.post("/v1/buildings", json={"name": "Annex"}, headers=admin_headers).json()["id"]
        for path in ("/v1/directory", f"/v1/buildings/{building_id}/places"):
            assert client.get(path).status_code == 401
            assert client.get(path, headers={"Authorization": "Bearer phone-secret"}).status_code == 200
