"""GET /v1/buildings/{id}/coverage on a building trained on synthetic scenes."""

from __future__ import annotations

from app.vision.coverage import Confusion, CoverageConfig, PlaceCoverage, _flags


def test_coverage_lists_every_place_with_figures_and_flags(trained_building):
    client, building_id, info = trained_building
    response = client.get(f"/v1/buildings/{building_id}/coverage", headers=info.headers)
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["building_id"] == building_id
    places = {p["tag"]: p for p in body["places"]}
    assert set(places) == set(info.tags)
    for tag, place in places.items():
        assert place["images"] == len(info.images[tag])
        assert place["walks"] == 1
        assert place["mean_features"] > 0
        # Two images in one walk, both within the hidden neighbourhood: nothing left to find.
        assert place["self_localization"] is None
        assert f"{tag} has 2 images; add at least 3" in place["flags"]
    assert body["flagged_places"] == len(info.tags)
    assert len(body["flags"]) >= len(info.tags)


def test_coverage_self_localizes_with_enough_images(app_client, admin_headers):
    from tests.conftest import build_trained

    building_id, info = build_trained(app_client, admin_headers, views_per_place=8)
    body = app_client.get(
        f"/v1/buildings/{building_id}/coverage", params={"per_place": 4}, headers=admin_headers
    ).json()
    for place in body["places"]:
        assert place["sampled"] == 4
        assert place["self_localization"] == 1.0, place
        assert place["confused_with"] == []
        assert not any("confused" in flag for flag in place["flags"])


def test_coverage_leaves_out_images_deleted_since_training(trained_building):
    client, building_id, info = trained_building
    for image_id in info.images["place-0"]:
        assert client.delete(f"/v1/buildings/{building_id}/images/{image_id}", headers=info.headers).status_code == 204
    places = {
        p["tag"]: p for p in client.get(f"/v1/buildings/{building_id}/coverage", headers=info.headers).json()["places"]
    }
    # The serving index still matches them from memory; the report counted them as mapped.
    assert places["place-0"]["images"] == 0 and places["place-0"]["sampled"] == 0
    assert "place-0 has 0 images; add at least 5" in places["place-0"]["flags"]
    assert places["place-1"]["images"] == len(info.images["place-1"])


def test_coverage_needs_the_admin_token(trained_building):
    client, building_id, _ = trained_building
    assert client.get(f"/v1/buildings/{building_id}/coverage").status_code == 401
    wrong = {"Authorization": "Bearer nope"}
    assert client.get(f"/v1/buildings/{building_id}/coverage", headers=wrong).status_code == 401


def test_coverage_of_an_untrained_building_is_409(app_client, admin_headers):
    building_id = app_client.post("/v1/buildings", json={"name": "Empty"}, headers=admin_headers).json()["id"]
    response = app_client.get(f"/v1/buildings/{building_id}/coverage", headers=admin_headers)
    assert response.status_code == 409
    assert response.json()["error"] == "not_trained"
    assert app_client.get("/v1/buildings/9999/coverage", headers=admin_headers).status_code == 404


def test_coverage_takes_a_compute_slot_and_one_thread(settings_factory, make_client, admin_headers):
    """Up to 300 localizations: with both slots computing and no queue the report is shed
    as a photo would be (503, Retry-After); admitted, it runs on one thread of the two,
    alone or not, so that a core stays free for the phones."""
    from tests.conftest import build_trained

    with make_client(settings_factory(cpu_workers=2, max_queue_depth=0)) as client:
        building_id, _ = build_trained(client, admin_headers)
        gate = client.app.state.admission
        url = f"/v1/buildings/{building_id}/coverage"
        with gate.admit():
            with gate.admit():
                shed = client.get(url, headers=admin_headers)
            beside_one = client.get(url, headers=admin_headers)
        alone = client.get(url, headers=admin_headers)
    assert shed.status_code == 503 and shed.json()["error"] == "overloaded", shed.text
    assert int(shed.headers["Retry-After"]) >= 1
    assert beside_one.status_code == alone.status_code == 200, beside_one.text
    assert (beside_one.json()["config"]["workers"], alone.json()["config"]["workers"]) == (1, 1)
    assert gate.admitted == 0


def test_flags_name_the_place_and_the_share():
    config = CoverageConfig()
    place = PlaceCoverage(
        "basement3/lefteatspace_east", images=1, walks=1, mean_features=300.0, sampled=0, self_localization=None
    )
    assert _flags(place, config) == ["basement3/lefteatspace_east has 1 image; add at least 4"]
    place = PlaceCoverage(
        "floor10/hallway",
        images=30,
        walks=2,
        mean_features=400.0,
        sampled=10,
        self_localization=0.7,
        confused_with=[Confusion("floor11/hallway", 3, 0.3)],
    )
    assert _flags(place, config) == ["floor10/hallway is confused with floor11/hallway in 30% of cases"]
