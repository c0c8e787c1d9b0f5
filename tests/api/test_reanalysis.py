"""A full training first re-analyses images whose features were made with other feature
settings (another long side, an older version's), from their stored originals, so one
index never mixes two kinds of descriptors; photos are described as the serving index's
images were."""

from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np

from app.models import Image, ImageFeatures
from app.services import images, localization
from app.vision import decode, features, localizer, ranking, vocabulary
from tests.conftest import wait_for_job
from tests.utils import scenes


def _train(client, building_id: int, headers: dict[str, str]) -> dict:
    response = client.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 50}, headers=headers)
    assert response.status_code == 202, response.text
    job = wait_for_job(client, response.json()["job_id"], headers)
    assert job["state"] == "succeeded", job
    return job["result"]


def test_a_full_training_reanalyses_images_made_with_other_feature_settings(trained_building):
    client, building_id, info = trained_building
    settings = client.app.state.settings
    assert info.job["result"]["images_reanalysed"] == 0
    legacy = info.images["place-0"]
    with client.app.state.session_factory() as session, session.begin():
        for image_id in legacy:
            row = session.get(ImageFeatures, image_id)
            # As a server analysing at long side 480 stored them, with descriptors to notice.
            row.config = {**row.config, "long_side": 480}
            row.descriptors = bytes(len(row.descriptors))
        assert images.stale_feature_ids(session, building_id) == sorted(legacy)

    assert _train(client, building_id, info.headers)["images_reanalysed"] == len(legacy)
    with client.app.state.session_factory() as session:
        assert images.stale_feature_ids(session, building_id) == []
        for image_id in legacy:
            row, image = session.get(ImageFeatures, image_id), session.get(Image, image_id)
            fresh = images.analyse(image.content, settings).feats
            assert row.config == asdict(images.feature_config())
            assert (row.keypoints, row.descriptors) == features.to_blobs(fresh)
            assert row.n_keypoints == len(fresh)
    assert _train(client, building_id, info.headers)["images_reanalysed"] == 0
    query, _ = scenes.view(info.textures["place-0"], seed=31)
    body = client.post(
        f"/v1/buildings/{building_id}/localize", files={"image": ("q.jpg", scenes.encode_jpeg(query), "image/jpeg")}
    ).json()
    assert body["tag"] == "place-0"


def test_photos_are_described_as_the_serving_indexs_images_were(trained_building):
    client, building_id, info = trained_building
    settings = client.app.state.settings
    serving = client.app.state.registry.get(building_id)
    query, _ = scenes.view(info.textures["place-1"], seed=5)
    data = scenes.encode_jpeg(query)
    recorded = serving.map_index.config["features"]
    assert recorded["describe_from_octave"] == -1

    def described(record: dict) -> np.ndarray:
        serving.map_index.config["features"] = record
        return localization.describe(serving, settings, [("q.jpg", data)])[0].query.descriptors

    try:
        current = described({**recorded, "describe_from_octave": 0})
        # An index stored before the field existed was made the only way there was then: -1.
        older = described({k: v for k, v in recorded.items() if k != "describe_from_octave"})
    finally:
        serving.map_index.config["features"] = recorded
    gray = decode.decode_gray(data, decode.DecodeConfig(max_long_side=recorded["long_side"]))
    cap = localization.query_keypoint_cap(recorded["max_keypoints"], settings.query_max_keypoints)
    for octave, got in ((0, current), (-1, older)):
        feats = features.extract(gray, features.FeatureConfig(max_keypoints=cap, describe_from_octave=octave))
        expected = ranking.encode(serving.map_index, feats.keypoints, feats.descriptors).descriptors
        np.testing.assert_allclose(got, expected, atol=1e-6)
    assert not np.allclose(current, older)


def test_a_photos_words_come_through_the_vocabulary_graph_at_the_presets_width(trained_building, monkeypatch):
    client, building_id, info = trained_building
    settings = client.app.state.settings
    assert localization.localizer_config(settings).query_ef_search == 16
    serving = client.app.state.registry.get(building_id)
    # A fresh quantizer over the same words, so whether its graph was built shows which
    # search a photo went through.
    fresh = vocabulary.Quantizer(serving.map_index.centroids)
    probe = replace(serving, map_index=replace(serving.map_index, quantizer=fresh))
    query, _ = scenes.view(info.textures["place-1"], seed=5)
    data = scenes.encode_jpeg(query)

    with monkeypatch.context() as patched:
        default = localizer.PRESETS["default"]
        patched.setitem(localizer.PRESETS, "default", replace(default, query_ef_search=0))
        exact = localization.describe(probe, settings, [("q.jpg", data)])
    assert fresh._graph is None
    approximate = localization.describe(probe, settings, [("q.jpg", data)])
    assert fresh._graph is not None

    recorded = serving.map_index.config["features"]
    gray = decode.decode_gray(data, decode.DecodeConfig(max_long_side=recorded["long_side"]))
    cap = localization.query_keypoint_cap(recorded["max_keypoints"], settings.query_max_keypoints)
    rootsift = features.root_sift(features.extract(gray, features.FeatureConfig(max_keypoints=cap)).descriptors)
    np.testing.assert_array_equal(exact[0].query.words, fresh.assign(rootsift))
    np.testing.assert_array_equal(approximate[0].query.words, fresh.assign(rootsift, ef_search=16))

    # FAB-MAP photos keep every keypoint and exact search, as its figures were measured.
    unbuilt = vocabulary.Quantizer(serving.map_index.centroids)
    probe = replace(serving, map_index=replace(serving.map_index, quantizer=unbuilt))
    fabmap_view = localization.describe(probe, settings, [("q.jpg", data)], scorer="fabmap")[0]
    assert unbuilt._graph is None
    all_points = features.extract(gray, features.FeatureConfig(max_keypoints=recorded["max_keypoints"]))
    np.testing.assert_array_equal(fabmap_view.query.words, unbuilt.assign(features.root_sift(all_points.descriptors)))
