import pytest


def test_health_needs_no_token(app_client):
    response = app_client.get("/health")
    assert response.status_code == 200
    assert response.json() == {"status": "ok", "unavailable_buildings": []}


def test_health_names_buildings_whose_index_is_unavailable_without_the_reason(app_client):
    app_client.app.state.registry.mark_unavailable(7, "stored index 3 could not be loaded: /secret/path")
    body = app_client.get("/health").json()
    assert body == {"status": "degraded", "unavailable_buildings": [7]}


@pytest.mark.parametrize(
    "method,path",
    [
        ("get", "/v1/buildings"),
        ("post", "/v1/buildings"),
        ("get", "/v1/buildings/1"),
        ("delete", "/v1/buildings/1"),
        ("put", "/v1/buildings/1/graph"),
        ("get", "/v1/buildings/1/graph"),
        ("post", "/v1/buildings/1/images"),
        ("get", "/v1/buildings/1/images"),
        ("post", "/v1/buildings/1/train"),
        ("get", "/v1/jobs/1"),
    ],
)
@pytest.mark.parametrize("headers", [{}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic abc"}])
def test_admin_routes_need_the_token(app_client, method, path, headers):
    response = getattr(app_client, method)(path, headers=headers)
    assert response.status_code == 401
    assert response.json()["error"] == "unauthorized"
    assert "wrong" not in response.text


def test_no_admin_token_configured_means_no_admin_access(settings_factory, make_client):
    with make_client(settings_factory(admin_token=None)) as client:
        assert client.get("/v1/buildings", headers={"Authorization": "Bearer "}).status_code == 401
        assert client.get("/v1/buildings", headers={"Authorization": "Bearer None"}).status_code == 401


def test_create_list_get_delete(app_client, admin_headers):
    response = app_client.post("/v1/buildings", json={"name": "IE Tower"}, headers=admin_headers)
    assert response.status_code == 201
    body = response.json()
    assert body["name"] == "IE Tower"
    assert body["image_count"] == 0 and body["node_count"] == 0
    assert body["index"]["state"] == "none"
    building_id = body["id"]

    listed = app_client.get("/v1/buildings", headers=admin_headers).json()["buildings"]
    assert [b["id"] for b in listed] == [building_id]
    got = app_client.get(f"/v1/buildings/{building_id}", headers=admin_headers).json()
    assert got["created_at"].endswith("Z") or got["created_at"].endswith("+00:00")

    assert app_client.delete(f"/v1/buildings/{building_id}", headers=admin_headers).status_code == 204
    assert app_client.get(f"/v1/buildings/{building_id}", headers=admin_headers).status_code == 404
    assert app_client.delete(f"/v1/buildings/{building_id}", headers=admin_headers).status_code == 404


def test_duplicate_name_is_409_and_bad_body_is_422(app_client, admin_headers):
    assert app_client.post("/v1/buildings", json={"name": "A"}, headers=admin_headers).status_code == 201
    conflict = app_client.post("/v1/buildings", json={"name": "A"}, headers=admin_headers)
    assert conflict.status_code == 409
    assert "already exists" in conflict.json()["detail"]
    missing = app_client.post("/v1/buildings", json={}, headers=admin_headers)
    assert missing.status_code == 422
    assert "name" in missing.json()["detail"]
    not_json = app_client.post(
        "/v1/buildings", content=b"{", headers={**admin_headers, "Content-Type": "application/json"}
    )
    assert not_json.status_code == 422


def test_unknown_building_and_job_are_404(app_client, admin_headers):
    assert app_client.get("/v1/buildings/999", headers=admin_headers).json()["error"] == "not_found"
    assert app_client.get("/v1/jobs/999", headers=admin_headers).status_code == 404
    assert app_client.get("/v1/buildings/abc", headers=admin_headers).status_code == 422


def test_delete_trained_building_removes_everything(trained_building):
    client, building_id, info = trained_building
    assert client.delete(f"/v1/buildings/{building_id}", headers=info.headers).status_code == 204
    assert client.get(f"/v1/buildings/{building_id}", headers=info.headers).status_code == 404
    assert client.get(f"/v1/jobs/{info.job['id']}", headers=info.headers).status_code == 404
    # The name is free again.
    again = client.post("/v1/buildings", json={"name": "Synthetic Tower"}, headers=info.headers)
    assert again.status_code == 201
    assert again.json()["index"]["state"] == "none"


def test_admin_mutations_are_audited(app_client, admin_headers):
    from sqlalchemy import select

    from app.models import AuditLog

    building = app_client.post("/v1/buildings", json={"name": "Audited"}, headers=admin_headers).json()["id"]
    app_client.post("/v1/buildings", json={"name": "Nope"}, headers={"Authorization": "Bearer wrong"})
    graph = {"nodes": [{"tag": "a", "name": "A"}], "edges": []}
    assert app_client.put(f"/v1/buildings/{building}/graph", json=graph, headers=admin_headers).status_code == 200
    with app_client.app.state.session_factory() as session:
        rows = session.execute(select(AuditLog.route, AuditLog.method, AuditLog.actor, AuditLog.outcome_status)).all()
    assert ("/v1/buildings", "POST", "admin", 201) in rows
    assert not any(actor == "anonymous" for _, _, actor, _ in rows)  # refused, and only logged
    # The route's template, not the path with its ids.
    assert ("/v1/buildings/{building_id}/graph", "PUT", "admin", 200) in rows


def test_a_building_says_whether_its_confidence_was_fitted_on_its_own_map(trained_building):
    """The synthetic building's self-calibration has too few answers for a fit, so its
    confidences come from the built-in model, and the building says so and what to do."""
    client, building_id, info = trained_building
    index = client.get(f"/v1/buildings/{building_id}", headers=info.headers).json()["index"]
    calibration = client.app.state.registry.get(building_id).map_index.calibration
    assert index["confidence"]["answered"] == calibration["answered"]["verified"] > 0
    assert index["confidence"]["right"] == calibration["right"]["verified"]
    assert "verified" not in calibration and index["confidence"]["fitted"] is False
    assert "built-in model" in index["confidence"]["note"] and "a fit needs 20" in index["confidence"]["note"]


def test_two_deletes_at_once_answer_one_204_and_404s(settings_factory, admin_headers):
    import httpx

    from tests.conftest import build_trained
    from tests.utils.live import at_once, live_server

    with live_server(settings_factory()) as (url, _app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id, _ = build_trained(admin, admin_headers)
        answers = at_once(url, 4, lambda client: client.delete(f"/v1/buildings/{building_id}", headers=admin_headers))
    # The ORM's delete of a row another request had just deleted was a 500 (StaleDataError).
    assert sorted(a.status_code for a in answers) == [204, 404, 404, 404], [a.text for a in answers]


@pytest.mark.parametrize(
    "same", ["Cafe\u0301 Tower", "Caf\u00e9 Tower\u200b", "\ufeffCaf\u00e9 Tower", " Caf\u00e9 Tower\u2060 "]
)
def test_a_name_that_only_looks_different_is_the_same_building(app_client, admin_headers, same):
    assert app_client.post("/v1/buildings", json={"name": "Caf\u00e9 Tower"}, headers=admin_headers).status_code == 201
    again = app_client.post("/v1/buildings", json={"name": same}, headers=admin_headers)
    assert again.status_code == 409 and "already exists" in again.json()["detail"]


@pytest.mark.parametrize(
    "name, detail",
    [("\u200b", "building name must not be empty"), ("Tower\x00", "contains the control character U+0000")],
)
def test_an_invisible_or_control_character_name_is_refused(app_client, admin_headers, name, detail):
    refused = app_client.post("/v1/buildings", json={"name": name}, headers=admin_headers)
    assert refused.status_code == 422 and detail in refused.json()["detail"]


def test_find_building_reads_a_name_as_create_stores_it(app_client, admin_headers):
    from app.services import buildings

    building_id = app_client.post("/v1/buildings", json={"name": "Caf\u00e9 Tower"}, headers=admin_headers).json()["id"]
    with app_client.app.state.session_factory() as session:
        assert buildings.find_building(session, "Cafe\u0301 Tower\u200b").id == building_id
        assert buildings.find_building(session, "\x00") is None
