"""services.localization: the localizer configuration comes from the settings; parsing the
tests, the photo recipe, the candidates and the answer of a small trained building."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import create_engine_from_settings, create_session_factory, migrate_to_head, session_scope
from app.errors import Conflict, InvalidInput
from app.navigation.graph import BuildingGraph
from app.schemas.localization import ImageMatch
from app.services import buildings, graph, images, training
from app.services.localization import (
    MAX_VIEWS,
    GraphCache,
    PhotoRecipe,
    _candidates,
    answer,
    describe,
    load_graph,
    localize,
    localizer_config,
    parse_tests,
    photo_quality,
    photo_recipe,
    query_keypoint_cap,
)
from app.services.serving import IndexRegistry, ServingIndex
from app.vision import decode, features
from app.vision.localizer import PRESETS
from app.vision.status import StatusConfig
from app.vision.verify import VerifyConfig
from tests.utils import scenes


def test_defaults_are_the_default_preset_on_the_servers_threads() -> None:
    default = PRESETS["default"]
    settings = Settings(admin_token="x")
    assert localizer_config(settings) == replace(default, verify=replace(default.verify, workers=settings.cpu_workers))
    assert localizer_config(Settings(admin_token="x", cpu_workers=3)).verify.workers == 3


def test_verification_caps_and_counts_come_from_the_config() -> None:
    config = localizer_config(Settings(admin_token="x"))
    assert (config.verify.query_points, config.verify.reference_points, config.verify_top_n) == (500, 1000, 30)
    assert config.verify.method == PRESETS["default"].verify.method


def test_a_negative_cap_is_refused() -> None:
    with pytest.raises(ValueError, match="query_points"):
        VerifyConfig(query_points=-1)


def test_a_photos_keypoint_cap_is_the_tighter_of_map_and_server() -> None:
    assert query_keypoint_cap(2000, 700) == 700
    assert query_keypoint_cap(500, 700) == 500
    assert query_keypoint_cap(2000, 0) == 2000
    assert query_keypoint_cap(0, 700) == 700
    assert query_keypoint_cap(0, 0) == 0


def test_the_query_keypoint_cap_comes_from_the_environment(monkeypatch) -> None:
    assert Settings(admin_token="x").query_max_keypoints == 700
    monkeypatch.setenv("WAYFINDER_QUERY_MAX_KEYPOINTS", "0")
    assert Settings(admin_token="x").query_max_keypoints == 0
    with pytest.raises(ValidationError, match="query_max_keypoints"):
        Settings(admin_token="x", query_max_keypoints=-5)


def test_the_query_quantizer_width_comes_from_the_localizer_preset(monkeypatch) -> None:
    assert localizer_config(Settings(admin_token="x")).query_ef_search == 16
    monkeypatch.setitem(PRESETS, "default", replace(PRESETS["default"], query_ef_search=0))
    assert localizer_config(Settings(admin_token="x")).query_ef_search == 0
    with pytest.raises(ValueError, match="query_ef_search"):
        replace(PRESETS["default"], query_ef_search=-1)
    assert "query_ef_search" not in PRESETS["default"].to_dict()  # not part of a calibration's record


def test_the_status_floors_come_from_the_config() -> None:
    from app.services.localization import decide
    from app.vision.confidence import Evidence

    # p = sigmoid(log1p(best_inliers) - 3): 0.61 at 30 inliers, over the 0.5 to be localized.
    calibration = {
        "verified": {"mean": [0.0] * 8, "scale": [1.0] * 8, "weights": [1, 0, 0, 0, 0, 0, 0, 0], "bias": -3.0},
        "look_alikes": {"stairs": [20, 30, 40, 50], "lobby": []},
    }
    evidence = Evidence(best_inliers=30)
    served = localizer_config(Settings(admin_token="x"))

    def status(tag: str, **thresholds: Any) -> str:
        config = replace(served, status=replace(served.status, **thresholds))
        return decide(config, evidence, True, tag, calibration)[0]

    defaults = served.status
    assert (defaults.localized_min_inliers, defaults.look_alike_percentile, defaults.unprobed_min_inliers) == (
        22,
        75,
        34,
    )
    # The lobby was never mistaken (22), the stairs' 75th percentile is 42.5, the atrium was not probed (34).
    assert [status(t) for t in ("lobby", "stairs", "atrium")] == ["localized", "uncertain", "uncertain"]
    lower = {"look_alike_percentile": 25, "unprobed_min_inliers": 30}  # 27.5: 30 inliers are enough
    assert [status(t, **lower) for t in ("lobby", "stairs", "atrium")] == ["localized", "localized", "localized"]
    lifted = {**lower, "localized_min_inliers": 31}  # the base lifts every floor
    assert [status(t, **lifted) for t in ("lobby", "stairs", "atrium")] == ["uncertain", "uncertain", "uncertain"]
    with pytest.raises(ValueError, match="look_alike_percentile"):
        StatusConfig(look_alike_percentile=101)
    with pytest.raises(ValueError, match="unprobed_min_inliers"):
        StatusConfig(unprobed_min_inliers=-1)
    with pytest.raises(ValueError, match="not_found_confidence"):
        StatusConfig(not_found_confidence=0.6, localized_confidence=0.5)


@dataclasses.dataclass
class _Trained:
    settings: Settings
    session_factory: sessionmaker[Session]
    building_id: int
    serving: ServingIndex
    textures: dict[str, np.ndarray]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_Trained]:
    """One building of places a - b - c, two photos each, trained once for the module
    (about 1.5 s) on a SQLite file: these cases call the service, not a database feature."""
    url = f"sqlite:///{Path(tmp_path_factory.mktemp('localization')) / 'wayfinder.db'}"
    migrate_to_head(url)
    settings = Settings(database_url=url, admin_token="x")
    engine = create_engine_from_settings(settings)
    session_factory = create_session_factory(engine)
    textures = {tag: scenes.place_texture(300 + p) for p, tag in enumerate("abc")}
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, "Audited").id
        graph.replace_graph(
            session,
            building_id,
            [graph.NodeSpec(t, t.upper()) for t in "abc"],
            [graph.EdgeSpec("a", "b", 10), graph.EdgeSpec("b", "c", 12)],
        )
        items = [
            images.IngestItem(f"{tag}{i}.jpg", scenes.encode_jpeg(view), tag, f"w{tag}", i + 1)
            for p, tag in enumerate("abc")
            for i, view in enumerate(scenes.sequence(textures[tag], 50 + p, 2))
        ]
        images.ingest(session, settings, building_id, items)
    _, serving = training.train_building(session_factory, settings, building_id, 30)
    yield _Trained(settings, session_factory, building_id, serving, textures)
    engine.dispose()


def _localize(
    trained: _Trained,
    photos: list[np.ndarray],
    serving: ServingIndex | None = None,
    building_id: int | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """The answer for ``photos`` from ``serving`` (default: the module's building's index)
    as ``building_id``'s index (default: the module's building)."""
    building_id = trained.building_id if building_id is None else building_id
    registry = IndexRegistry()
    registry.swap(building_id, serving or trained.serving)
    with trained.session_factory() as session:
        return localize(
            session,
            trained.settings,
            registry,
            building_id,
            [(f"p{i}.jpg", scenes.encode_jpeg(p)) for i, p in enumerate(photos)],
            graphs=GraphCache(),
            **kwargs,
        )


@pytest.mark.parametrize("raw", ["none", "NONE", " None "])
def test_tests_none_is_read_in_any_case(raw: str) -> None:
    # Test names are case-insensitive ("Homography" runs the homography test), so "None"
    # must run none, not be refused as "'none' stands alone".
    assert parse_tests(raw, 3) == ()
    assert parse_tests(" Homography , GRAPH ", 1) == ("homography", "graph")


def test_five_photos_are_localized_and_six_are_refused(trained: _Trained) -> None:
    """``MAX_VIEWS`` (5) is the most a request may send: five photos are a sequence, not a 422."""
    photos = [scenes.view(trained.textures["b"], seed=60 + i)[0] for i in range(MAX_VIEWS)]
    body = _localize(trained, photos, threads=1)
    assert body["tests"]["sequence"]["views"] == MAX_VIEWS and len(body["keypoints"]) == MAX_VIEWS
    assert body["tag"] == "b"
    with pytest.raises(InvalidInput, match="send at most 5"):
        _localize(trained, photos + photos[:1], threads=1)


def test_an_index_without_fabmap_refuses_the_scorer_with_a_409(trained: _Trained) -> None:
    """An index from a release without FAB-MAP asked with scorer=fabmap is the caller's
    conflict to resolve (train again), not a 500 from the localizer's ValueError."""
    plain = dataclasses.replace(
        trained.serving, map_index=dataclasses.replace(trained.serving.map_index, fabmap=None, fabmap_tags=[])
    )
    photo = scenes.view(trained.textures["a"], seed=70)[0]
    with pytest.raises(Conflict, match="trained without FAB-MAP") as refused:
        _localize(trained, [photo], serving=plain, scorer="fabmap")
    assert refused.value.status_code == 409


def test_a_fabmap_sequences_confidence_is_the_mean_of_its_views_posteriors(trained: _Trained) -> None:
    """Each view's posterior at its place on the path, averaged: three views that each
    place "a" give their mean, a probability in 0..1, not their sum."""
    views = [scenes.view(trained.textures["a"], seed=80 + i)[0] for i in range(3)]
    alone = [_localize(trained, [v], scorer="fabmap", tests="homography") for v in views]
    assert [body["tests"]["fabmap"]["best"] for body in alone] == ["a"] * 3
    walked = _localize(trained, views, scorer="fabmap", threads=1)
    assert walked["tests"]["sequence"]["path"] == ["a"] * 3
    mean = sum(body["tests"]["fabmap"]["probability"] for body in alone) / 3
    assert 0.0 <= walked["confidence"] <= 1.0
    assert walked["confidence"] == pytest.approx(mean, abs=1e-4), [b["tests"]["fabmap"] for b in alone]


def test_a_fabmap_sequences_candidates_are_its_current_views_posteriors(trained: _Trained) -> None:
    """A sum of posteriors along a path (how a tf-idf sequence ranks its candidates) is
    not a probability: at "b" after two views of "a", the candidates stay the current
    view's posteriors, not "b" 3 parts to "a" 2."""
    views = [scenes.view(trained.textures[t], seed=84 + i)[0] for i, t in enumerate("baa")]
    walked = _localize(trained, views, scorer="fabmap", threads=1)
    assert walked["tests"]["sequence"]["path"] == ["b", "a", "a"]
    current = _localize(trained, views[:1], scorer="fabmap", threads=1)
    assert walked["candidates"] == current["candidates"]
    assert walked["candidates"][0]["tag"] == "b"


def test_an_answer_verifies_as_many_images_as_its_config_says(trained: _Trained) -> None:
    """The number of images verified is the localizer configuration's, as a bench passes it."""
    photo = [("p.jpg", scenes.encode_jpeg(scenes.view(trained.textures["b"], seed=61)[0]))]
    views = describe(trained.serving, trained.settings, photo)
    with trained.session_factory() as session:
        building_graph = load_graph(session, trained.building_id)
    served = localizer_config(trained.settings)
    for top_n in (2, 5):
        config = replace(served, verify_top_n=top_n)
        body = answer(trained.serving, building_graph, trained.settings, views, ("homography",), config=config)
        assert body["tests"]["homography"]["checked"] == top_n and body["tag"] == "b"


def test_each_match_names_the_photo_it_belongs_to(trained: _Trained) -> None:
    """A sequence's matches are its current photo's (view 0), whatever place the path answers."""
    views = [scenes.view(trained.textures[t], seed=84 + i)[0] for i, t in enumerate("baa")]
    walked = _localize(trained, views, threads=1)
    alone = _localize(trained, views[:1], threads=1)
    assert walked["matches"] and all(m["view"] == 0 for m in walked["matches"])
    assert [m["image_id"] for m in walked["matches"]] == [m["image_id"] for m in alone["matches"]]
    assert ImageMatch.model_fields["view"].description  # documented in /openapi.json


def test_an_answer_lists_its_ten_best_matches_of_more(trained: _Trained) -> None:
    """A hall mapped with 11 photos, beside two places of one photo each: ranking alone
    keeps every hall photo, and the answer lists the 10 best, best first. One walk per photo
    keeps the training's self-calibration short (no walk is long enough for sequences)."""
    others = ["lift", "desk"]
    hall = scenes.place_texture(390)
    with session_scope(trained.session_factory) as session:
        building_id = buildings.create_building(session, "Eleven views").id
        graph.replace_graph(
            session,
            building_id,
            [graph.NodeSpec(t, t.title()) for t in ["hall", *others]],
            [graph.EdgeSpec("hall", t, 5) for t in others],
        )
        items = [
            images.IngestItem(f"hall{i}.jpg", scenes.encode_jpeg(view), "hall", f"w{i}", 1)
            for i, view in enumerate(scenes.sequence(hall, 91, 11))
        ]
        items += [
            images.IngestItem(
                f"{t}.jpg", scenes.encode_jpeg(scenes.view(scenes.place_texture(391 + p), 92)[0]), t, f"w{t}", 1
            )
            for p, t in enumerate(others)
        ]
        images.ingest(session, trained.settings, building_id, items)
    _, serving = training.train_building(trained.session_factory, trained.settings, building_id, 200)
    body = _localize(trained, [scenes.view(hall, seed=93)[0]], serving=serving, building_id=building_id, tests="none")
    assert body["tag"] == "hall"
    hall_ids = {m["image_id"] for m in body["matches"] if m["tag"] == "hall"}
    similarities = [m["similarity"] for m in body["matches"]]
    assert len(hall_ids) == len(similarities) == 10 and similarities == sorted(similarities, reverse=True)


def test_a_photo_is_described_as_the_maps_images_were_whatever_the_servers_settings(
    trained: _Trained, monkeypatch
) -> None:
    """The index was trained at long side 640; a server started since with 800 must still
    describe photos at 640 (else they match nothing), and tf-idf photos get their words by
    the preset's HNSW width while FAB-MAP photos use the exact search (ef_search 0)."""
    monkeypatch.setattr(images, "FEATURES", replace(images.FEATURES, long_side=800))
    monkeypatch.setitem(PRESETS, "default", replace(PRESETS["default"], query_ef_search=24))
    settings = Settings(admin_token="x", query_max_keypoints=300)
    assert trained.serving.map_index.config["features"]["long_side"] == 640
    tfidf = photo_recipe(trained.serving, settings)
    assert (tfidf.decode.max_long_side, tfidf.features.long_side) == (640, 640)
    assert (tfidf.ef_search, tfidf.on_grid) == (24, False)
    assert tfidf.features.max_keypoints == query_keypoint_cap(
        trained.serving.map_index.config["features"]["max_keypoints"], 300
    )
    fabmap = photo_recipe(trained.serving, settings, "fabmap")
    assert (fabmap.decode.max_long_side, fabmap.ef_search) == (640, 0)


def test_a_photo_at_the_smallest_native_size_has_its_fine_detail_measured() -> None:
    """A photo whose long side is ``min_long_side`` (480) is described at its own size,
    so its finest scale is its own and counts; one pixel smaller it is upscaled, and
    the interpolation's finest scale says nothing about the photo."""
    config = features.FeatureConfig()
    recipe = PhotoRecipe(decode.DecodeConfig(max_long_side=config.long_side), config, 0, False)
    sharp = scenes.place_texture(5, (480, 360))
    feats = features.extract(sharp, config, on_grid=False)
    assert feats.image_size == (480, 360)  # not resized
    assert photo_quality(sharp, feats, recipe).fine_detail is not None
    smaller = sharp[:, :479]
    assert photo_quality(smaller, features.extract(smaller, config, on_grid=False), recipe).fine_detail is None


def _chain(n: int) -> BuildingGraph:
    tags = [f"p{i:02d}" for i in range(n)]
    return BuildingGraph.from_spec(
        [{"tag": t, "name": t.upper()} for t in tags],
        [{"from": a, "to": b, "steps": 1} for a, b in zip(tags, tags[1:])],
    )


def test_candidates_put_the_answer_first_then_rank_by_share_and_keep_ten() -> None:
    """The graph test may answer with a place that holds less evidence than another, or
    none: the answer still leads, the rest follow by score, and the scores are shares."""
    g = _chain(12)
    scores = {f"p{i:02d}": float(i + 1) for i in range(12)}  # p11 holds the most (12 of 78)
    scores["gone"] = 100.0  # a tag no longer in the graph counts for nothing
    ranked = _candidates(g, scores, "p03")
    assert [c["tag"] for c in ranked] == ["p03", "p11", "p10", "p09", "p08", "p07", "p06", "p05", "p04", "p02"]
    assert [c["score"] for c in ranked[:3]] == [round(4 / 78, 4), round(12 / 78, 4), round(11 / 78, 4)]
    assert ranked[0]["name"] == "P03"
    # An answer without evidence of its own is still the first candidate, at 0; with no
    # evidence at all its share is 0, not a division by zero.
    assert [(c["tag"], c["score"]) for c in _candidates(g, {"p01": 3.0, "p02": 1.0}, "p05")] == [
        ("p05", 0.0),
        ("p01", 0.75),
        ("p02", 0.25),
    ]
    assert _candidates(g, {}, "p05") == [{"tag": "p05", "name": "P05", "score": 0.0}]
    assert _candidates(g, {}, None) == []
