"""Incremental training: new images and places on the serving index's vocabulary, deleted
images dropped, the retrain advice, and failures that leave the previous index serving."""

from __future__ import annotations

import numpy as np
from sqlalchemy import select, update

from app.models import Image, ImageFeatures, MapIndexRecord
from app.services.buildings import RETRAIN_CHANGED_SHARE, retrain_advice
from app.services.training import NO_INDEX_TO_EXTEND
from app.vision import calibration, localizer, status
from tests.conftest import build_trained, graph_for, wait_for_job
from tests.utils import scenes


def _jpeg(image: np.ndarray) -> tuple[str, bytes, str]:
    return ("q.jpg", scenes.encode_jpeg(image), "image/jpeg")


def _add_place(client, building_id: int, info, tag: str, seed: int, views: int = 2) -> list[int]:
    """Add ``tag`` to the graph (existing tags keep their nodes) and upload its views."""
    tags = info.tags + [tag]
    assert (
        client.put(f"/v1/buildings/{building_id}/graph", json=graph_for(tags), headers=info.headers).status_code == 200
    )
    info.tags = tags
    texture = scenes.place_texture(seed)
    info.textures[tag] = texture
    files = [
        ("files", (f"{tag}-{i}.jpg", scenes.encode_jpeg(image), "image/jpeg"))
        for i, image in enumerate(scenes.sequence(texture, 50 * seed, views))
    ]
    response = client.post(
        f"/v1/buildings/{building_id}/images",
        files=files,
        data={"tag": tag, "walk": f"walk-{tag}", "order": "1"},
        headers=info.headers,
    )
    assert response.status_code == 201, response.text
    info.images[tag] = [image["id"] for image in response.json()["images"]]
    return info.images[tag]


def _train(client, building_id: int, headers: dict, body: dict) -> dict:
    response = client.post(f"/v1/buildings/{building_id}/train", json=body, headers=headers)
    assert response.status_code == 202, response.text
    return wait_for_job(client, response.json()["job_id"], headers)


def _index(client, building_id: int, headers: dict) -> dict:
    return client.get(f"/v1/buildings/{building_id}", headers=headers).json()["index"]


def _localize(client, building_id: int, image: np.ndarray) -> dict:
    response = client.post(f"/v1/buildings/{building_id}/localize", files={"image": _jpeg(image)})
    assert response.status_code == 200, response.text
    return response.json()


def test_incremental_training_adds_a_new_place_that_localize_finds(trained_building):
    client, building_id, info = trained_building
    query, _ = scenes.view(scenes.place_texture(4242), seed=4243)
    assert _localize(client, building_id, query)["tag"] != "place-new"
    added = _add_place(client, building_id, info, "place-new", seed=4242)

    job = _train(client, building_id, info.headers, {"mode": "incremental"})
    assert job["state"] == "succeeded", job
    result = job["result"]
    assert (result["mode"], result["version"], result["images_added"], result["images_removed"]) == (
        "incremental",
        2,
        2,
        0,
    )
    assert result["vocabulary_id"] == info.job["result"]["vocabulary_id"] and result["vocabulary_size"] == 50
    assert result["base_index_id"] == info.job["result"]["index_id"]

    body = _localize(client, building_id, query)
    assert body["tag"] == "place-new" and body["index_version"] == 2
    assert body["matches"][0]["image_id"] in added
    # The old places still localize.
    assert _localize(client, building_id, scenes.view(info.textures["place-1"], seed=777)[0])["tag"] == "place-1"

    index = _index(client, building_id, info.headers)
    assert (index["state"], index["version"], index["mode"], index["n_images"]) == ("ready", 2, "incremental", 8)
    with client.app.state.session_factory() as session:
        record = session.get(MapIndexRecord, result["index_id"])
        config = record.config
        assert record.vocabulary_id == result["vocabulary_id"] and record.n_images == 8
    update_block = config["update"]
    assert config["mode"] == "incremental" and update_block["base_index_id"] == result["base_index_id"]
    assert update_block["added_image_ids"] == added and update_block["removed_image_ids"] == []
    assert update_block["new_tags"] == ["place-new"] and update_block["images_at_full"] == 6
    # The calibration of version 1 is kept; the new tag has no place reliability of its own.
    serving = client.app.state.registry.get(building_id).map_index
    assert "place-new" in serving.fabmap_tags
    for kind in ("verified", "unverified"):
        assert "place-new" not in (serving.calibration.get(kind) or {}).get("place_reliability", {})
    # Each place was filmed in its own walk, so training probed look-alikes for every old
    # place; none knew the new one, which keeps the legacy inlier floor.
    look_alikes = serving.calibration["look_alikes"]
    assert set(look_alikes) == {"place-0", "place-1", "place-2"}
    assert status.localized_floor(serving.calibration, "place-new", 22, 75) == status.LEGACY_LOCALIZED_MIN_INLIERS


def test_deleted_images_drop_out_and_a_restart_loads_cleanly(settings_factory, make_client, admin_headers):
    settings = settings_factory()
    with make_client(settings) as client:
        building_id, info = build_trained(client, admin_headers)
        gone = info.images["place-2"] + info.images["place-0"][:1]
        for image_id in gone:
            assert (
                client.delete(f"/v1/buildings/{building_id}/images/{image_id}", headers=admin_headers).status_code
                == 204
            )
        # The serving index keeps working from memory and says what is stale.
        index = _index(client, building_id, admin_headers)
        assert index["state"] == "ready" and "3 images of the serving index were deleted" in index["reason"]
        query = scenes.view(info.textures["place-2"], seed=555)[0]
        assert _localize(client, building_id, query)["tag"] == "place-2"

        job = _train(client, building_id, admin_headers, {"mode": "incremental"})
        assert job["state"] == "succeeded", job
        assert (job["result"]["images_added"], job["result"]["images_removed"]) == (0, 3)
        serving = client.app.state.registry.get(building_id).map_index
        assert not set(gone) & set(serving.image_ids.tolist()) and "place-2" not in serving.tags
        assert "place-2" not in serving.fabmap_tags
        body = _localize(client, building_id, query)
        assert body["tag"] != "place-2" and not {m["image_id"] for m in body["matches"]} & set(gone)
        assert _index(client, building_id, admin_headers)["reason"] is None
        before = serving
    with make_client(settings) as client:
        index = _index(client, building_id, admin_headers)
        assert (index["state"], index["version"], index["reason"]) == ("ready", 2, None)
        after = client.app.state.registry.get(building_id).map_index
        assert after.image_ids.tolist() == before.image_ids.tolist() and after.fabmap_tags == before.fabmap_tags
        assert _localize(client, building_id, scenes.view(info.textures["place-1"], seed=777)[0])["tag"] == "place-1"


def test_a_restart_after_deletions_without_training_drops_them_in_memory(settings_factory, make_client, admin_headers):
    settings = settings_factory()
    with make_client(settings) as client:
        building_id, info = build_trained(client, admin_headers)
        gone = info.images["place-1"][0]
        assert client.delete(f"/v1/buildings/{building_id}/images/{gone}", headers=admin_headers).status_code == 204
    with make_client(settings) as client:
        index = _index(client, building_id, admin_headers)
        assert (index["state"], index["version"], index["n_images"]) == ("ready", 1, 5)
        assert "were deleted before it was loaded" in index["reason"]
        assert gone not in client.app.state.registry.get(building_id).map_index.image_ids.tolist()
        assert _localize(client, building_id, scenes.view(info.textures["place-1"], seed=777)[0])["tag"] == "place-1"
        job = _train(client, building_id, admin_headers, {"mode": "incremental"})
        assert job["state"] == "succeeded" and job["result"]["images_removed"] == 1, job
        with client.app.state.session_factory() as session:
            config = session.get(MapIndexRecord, job["result"]["index_id"]).config
        assert config["update"]["removed_image_ids"] == [gone]
        assert _index(client, building_id, admin_headers)["reason"] is None


def test_mode_is_validated_and_incremental_needs_an_index(app_client, admin_headers):
    building_id = app_client.post("/v1/buildings", json={"name": "Fresh"}, headers=admin_headers).json()["id"]
    app_client.put(f"/v1/buildings/{building_id}/graph", json=graph_for(["a"]), headers=admin_headers)
    files = [
        ("files", (f"{i}.jpg", scenes.encode_jpeg(image), "image/jpeg"))
        for i, image in enumerate(scenes.sequence(scenes.place_texture(9), 90, 2))
    ]
    assert (
        app_client.post(
            f"/v1/buildings/{building_id}/images", files=files, data={"tag": "a"}, headers=admin_headers
        ).status_code
        == 201
    )
    url = f"/v1/buildings/{building_id}/train"
    assert app_client.post(url, json={"mode": "partial"}, headers=admin_headers).status_code == 422
    both = app_client.post(url, json={"mode": "incremental", "vocabulary_size": 40}, headers=admin_headers)
    assert both.status_code == 422 and "vocabulary_size" in both.json()["detail"]
    none = app_client.post(url, json={"mode": "incremental"}, headers=admin_headers)
    assert none.status_code == 409 and none.json()["detail"] == NO_INDEX_TO_EXTEND
    assert (
        app_client.post("/v1/buildings/999/train", json={"mode": "incremental"}, headers=admin_headers).status_code
        == 404
    )
    # The default stays a full training. (At 30 words, each word was in both views of the one
    # place: a training that could match nothing, now refused.)
    job = wait_for_job(app_client, app_client.post(url, json={}, headers=admin_headers).json()["job_id"], admin_headers)
    assert job["state"] == "succeeded" and job["result"]["mode"] == "full"


def test_retrain_advice_appears_only_when_much_changed(trained_building):
    client, building_id, info = trained_building
    index = _index(client, building_id, info.headers)
    assert (index["mode"], index["retrain_advisable"], index["advice"]) == ("full", False, None)
    assert index["advice_numbers"]["train_mean_distance"] > 0

    _add_place(client, building_id, info, "place-a", seed=601, views=1)  # 1 of 6: under the share
    job = _train(client, building_id, info.headers, {"mode": "incremental"})
    assert job["state"] == "succeeded", job
    index = _index(client, building_id, info.headers)
    numbers = index["advice_numbers"]
    assert index["retrain_advisable"] is False and index["advice"] is None
    assert (numbers["images_at_full"], numbers["added_since_full"], numbers["changed_share"]) == (6, 1, round(1 / 6, 4))
    assert numbers["added_mean_distance"] > 0

    _add_place(client, building_id, info, "place-b", seed=602, views=3)  # 4 of 6 in all: over the share
    job = _train(client, building_id, info.headers, {"mode": "incremental"})
    assert job["state"] == "succeeded", job
    index = _index(client, building_id, info.headers)
    assert index["advice_numbers"]["changed_share"] == round(4 / 6, 4) > RETRAIN_CHANGED_SHARE
    assert index["retrain_advisable"] is True and "since the last full training" in index["advice"]

    # A full training resets the baseline.
    job = _train(client, building_id, info.headers, {"vocabulary_size": 50})
    assert job["state"] == "succeeded", job
    index = _index(client, building_id, info.headers)
    assert (index["version"], index["mode"], index["retrain_advisable"]) == (4, "full", False)


def test_retrain_advice_on_a_poorly_fitting_vocabulary():
    base = {
        "mode": "incremental",
        "quantization": {"train_mean_distance": 0.5},
        "update": {
            "mode": "incremental",
            "images_at_full": 100,
            "added_since_full": 10,
            "removed_since_full": 0,
            "added_descriptors_since_full": 50_000,
            "added_mean_distance_since_full": 0.52,
        },
    }
    advisable, advice, numbers = retrain_advice(base)
    assert not advisable and advice is None and numbers["distance_ratio"] == 1.04
    poor = {**base, "update": {**base["update"], "added_mean_distance_since_full": 0.6}}
    advisable, advice, numbers = retrain_advice(poor)
    assert advisable and "fit the vocabulary poorly" in advice and numbers["distance_ratio"] == 1.2
    few = {**poor, "update": {**poor["update"], "added_descriptors_since_full": 100}}
    assert retrain_advice(few)[0] is False and retrain_advice(few)[2]["distance_ratio"] is None
    assert retrain_advice({"quantization": {"train_mean_distance": 0.5}}) == (
        False,
        None,
        {"mode": "full", "train_mean_distance": 0.5},
    )


def test_retrain_advice_for_an_index_calibrated_with_an_older_localizer():
    current = localizer.PRESETS["default"].to_dict()
    sampling = calibration.CalibrationSampling().to_dict()
    assert retrain_advice({"mode": "full", "localizer": current, "calibration_sampling": sampling})[:2] == (False, None)
    older = {**current, "inlier_power": 2.0, "neighbour_support": 0.25}
    del older["graph_winner"]  # before the choice existed
    advisable, advice, numbers = retrain_advice({"mode": "full", "localizer": older, "calibration_sampling": sampling})
    assert advisable and "older localizer" in advice and "graph_winner None -> 'best_image'" in advice
    assert numbers["localizer_changes"] == {
        "graph_winner": [None, "best_image"],
        "inlier_power": [2.0, 3.0],
        "neighbour_support": [0.25, 0.0],
    }
    before_early_exit = {k: v for k, v in current.items() if not k.startswith("early_exit")}
    advisable, advice, numbers = retrain_advice(
        {"mode": "full", "localizer": before_early_exit, "calibration_sampling": sampling}
    )
    assert advisable and "early_exit_inliers None -> 40" in advice
    assert numbers["localizer_changes"] == {"early_exit_top": [None, 5], "early_exit_inliers": [None, 40]}
    # The settings-controlled fields (top_k, min_inliers, ...) are not a reason.
    assert (
        retrain_advice({"mode": "full", "localizer": {**current, "top_k": 5}, "calibration_sampling": sampling})[0]
        is False
    )


def test_retrain_advice_for_an_index_calibrated_on_other_samples():
    current = localizer.PRESETS["default"].to_dict()
    sampling = calibration.CalibrationSampling().to_dict()
    other = {**sampling, "unseen_share": sampling["unseen_share"] + 0.1}
    advisable, advice, numbers = retrain_advice({"mode": "full", "localizer": current, "calibration_sampling": other})
    assert advisable and "other self-calibration samples" in advice and "unseen_share" in advice
    assert numbers["calibration_sampling_changes"] == {
        "unseen_share": [other["unseen_share"], sampling["unseen_share"]]
    }
    # An index that recorded its localizer but not its sampling was fitted with the sampling of then.
    unrecorded = calibration.UNRECORDED_CALIBRATION_SAMPLING.to_dict()
    advisable, _, numbers = retrain_advice({"mode": "full", "localizer": current})
    assert advisable is (unrecorded != sampling)
    assert numbers["calibration_sampling_changes"] == {
        k: [unrecorded[k], v] for k, v in sampling.items() if unrecorded[k] != v
    }
    # An index with no localizer record at all (hand-made configs, very old releases): nothing to compare.
    assert "calibration_sampling_changes" not in retrain_advice({"mode": "full"})[2]


def test_a_failed_incremental_job_leaves_the_previous_index_serving(trained_building):
    client, building_id, info = trained_building
    added = _add_place(client, building_id, info, "place-x", seed=777, views=1)
    with client.app.state.session_factory() as session, session.begin():
        session.execute(
            update(ImageFeatures).where(ImageFeatures.image_id == added[0]).values(descriptors=b"\x01\x02\x03")
        )
    job = _train(client, building_id, info.headers, {"mode": "incremental"})
    assert job["state"] == "failed" and job["result"] is None and job["error"]
    index = _index(client, building_id, info.headers)
    assert (index["state"], index["version"], index["mode"]) == ("ready", 1, "full")
    with client.app.state.session_factory() as session:
        assert session.scalars(
            select(MapIndexRecord.version).where(MapIndexRecord.building_id == building_id)
        ).all() == [1]
        assert session.get(Image, added[0]) is not None
    assert _localize(client, building_id, scenes.view(info.textures["place-1"], seed=777)[0])["tag"] == "place-1"


def test_cli_train_mode_incremental(tmp_path, database_factory, monkeypatch, capsys):
    import json

    from app.cli import main
    from tests.test_cli import write_dataset

    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    manifest, graph = write_dataset(tmp_path / "first", views=2)
    assert main(["import", "Tower", str(manifest), "--graph", str(graph)]) == 0
    assert main(["train", "Tower", "--mode", "incremental"]) == 2
    assert "no trained index to extend" in capsys.readouterr().err
    assert main(["train", "Tower", "--vocabulary-size", "40"]) == 0
    capsys.readouterr()
    more, _ = write_dataset(tmp_path / "second", views=3)  # the first two views are the same bytes
    assert main(["import", "Tower", str(more)]) == 0
    assert "3 stored, 6 already there" in capsys.readouterr().err
    assert main(["train", "Tower", "--mode", "incremental", "--vocabulary-size", "40"]) == 2
    assert main(["train", "Tower", "--mode", "incremental"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (result["mode"], result["version"], result["images_added"], result["n_images"]) == ("incremental", 2, 3, 9)
    assert result["vocabulary_size"] == 40


def test_an_image_uploaded_after_the_newest_was_deleted_gets_a_new_id_and_is_indexed(trained_building):
    # SQLite gave the next row the largest id in use plus one: the new image took the deleted
    # one's id, and incremental training, which compares ids, saw nothing to add or drop.
    client, building_id, info = trained_building
    newest = max(max(ids) for ids in info.images.values())
    assert client.delete(f"/v1/buildings/{building_id}/images/{newest}", headers=info.headers).status_code == 204
    added = _add_place(client, building_id, info, "place-new", seed=4242, views=1)
    assert added[0] > newest

    job = _train(client, building_id, info.headers, {"mode": "incremental"})
    assert job["state"] == "succeeded", job
    assert (job["result"]["images_added"], job["result"]["images_removed"]) == (1, 1)
    served = client.app.state.registry.get(building_id).map_index
    assert newest not in served.image_ids.tolist() and added[0] in served.image_ids.tolist()
    body = _localize(client, building_id, scenes.view(info.textures["place-new"], seed=4243)[0])
    assert body["tag"] == "place-new" and body["matches"][0]["image_id"] == added[0]


def test_an_incremental_training_never_replaces_a_full_one_committed_meanwhile(trained_building) -> None:
    """An update is built on the index that served when it started. A full training that
    commits meanwhile (the CLI beside a server) must win: the update is a Conflict. An
    update handed a stale in-memory base extends the index that serves now instead."""
    import pytest

    from app.errors import Conflict
    from app.services.training import train_building, update_building

    client, building_id, info = trained_building
    factory, settings = client.app.state.session_factory, client.app.state.settings
    stale = client.app.state.registry.peek(building_id)[0]
    assert (stale.version, stale.map_index.quantizer.size) == (1, 50)
    _add_place(client, building_id, info, "place-new", seed=4242, views=1)
    full: list = []

    def progress(fraction: float, message: str) -> None:
        if message.startswith("quantizing") and not full:  # after it read the serving index
            full.append(train_building(factory, settings, building_id, vocabulary_size=40)[0])

    with pytest.raises(Conflict, match="changed during the update"):
        update_building(factory, settings, building_id, progress=progress, base=stale)
    with factory() as session:
        assert session.scalars(
            select(MapIndexRecord.version)
            .where(MapIndexRecord.building_id == building_id)
            .order_by(MapIndexRecord.version)
        ).all() == [1, 2]
    result, _ = update_building(factory, settings, building_id, base=stale)
    assert (result.version, result.base_index_id, result.vocabulary_id) == (3, full[0].index_id, full[0].vocabulary_id)
    assert (result.vocabulary_size, result.images_added, result.n_images) == (40, 0, 7)
