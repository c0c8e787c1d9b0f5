"""Services without HTTP: the synchronous training use case, the registry, session_scope."""

import re

import cv2
import numpy as np
import pytest
from sqlalchemy import func, select

from app.db import session_scope
from app.errors import Conflict, IndexUnavailable, InvalidGraph, NotFound, NotTrained, TooFewImages
from app.models import Building, Image, ImageFeatures
from app.services import buildings, graph, images, localization, training
from app.services.serving import IndexRegistry, load_serving_index
from app.vision import features
from tests.utils import scenes


def test_session_scope_rolls_back_on_error(database):
    _, session_factory = database
    with pytest.raises(RuntimeError):
        with session_scope(session_factory) as session:
            buildings.create_building(session, "Rolled back")
            raise RuntimeError("boom")
    with session_factory() as session:
        assert session.scalar(select(func.count(Building.id))) == 0


def _two_places_mapped(database, name: str) -> int:
    """A building of places a and b, two photos each; its id. Trained with 200 words: at 30,
    each word is in all four photos, and such a training is refused (it could match nothing)."""
    settings, session_factory = database
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, name).id
        graph.replace_graph(session, building_id, [graph.NodeSpec("a", "A"), graph.NodeSpec("b", "B")], [])
        items = [
            images.IngestItem(f"{tag}{i}.jpg", scenes.encode_jpeg(view), tag, "w", i)
            for p, tag in enumerate("ab")
            for i, view in enumerate(scenes.sequence(scenes.place_texture(p), 10 * p, 2))
        ]
        results = images.ingest(session, settings, building_id, items)
        assert [r.duplicate for r in results] == [False] * 4
    return building_id


def test_train_building_synchronously_then_reload(database):
    settings, session_factory = database
    building_id = _two_places_mapped(database, "Sync")

    reports: list[float] = []
    result, serving = training.train_building(
        session_factory, settings, building_id, 200, lambda fraction, message: reports.append(fraction)
    )
    assert reports == sorted(reports) and reports[0] == 0.0 and reports[-1] >= 0.95
    assert (result.version, result.n_images, result.vocabulary_size) == (1, 4, 200)
    assert serving.map_index.config["features"]["long_side"] == images.FEATURES.long_side == 640

    registry = IndexRegistry()
    with pytest.raises(NotTrained):
        registry.get(building_id)
    registry.load_all(session_factory)
    loaded = registry.get(building_id)
    assert loaded.version == 1 and loaded.map_index.image_ids.tolist() == serving.map_index.image_ids.tolist()
    registry.mark_unavailable(building_id, "disk on fire")
    with pytest.raises(IndexUnavailable, match="disk on fire"):
        registry.get(building_id)
    registry.drop(building_id)  # the building was deleted: so it stays, whatever a late load brings
    with pytest.raises(NotFound):
        registry.get(building_id)
    with session_factory() as session:
        with pytest.raises(LookupError):
            load_serving_index(session, building_id, 999)


def test_training_refuses_too_few_images_and_unknown_buildings(database):
    settings, session_factory = database
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, "Small").id
    with pytest.raises(TooFewImages):
        training.train_building(session_factory, settings, building_id)
    with pytest.raises(NotFound):
        training.train_building(session_factory, settings, 999)
    with session_factory() as session:
        assert session.scalar(select(func.count(Image.id))) == 0


def test_a_training_whose_words_are_in_every_image_is_refused_and_stores_nothing(database):
    """30 words over 12 photos of one hall and one of a lift: each word is in all 13 images,
    so every idf is 0 and the index would find nothing (what a test of the answer's match
    cap first met). The training says so, and the building stays untrained; the default
    vocabulary of the same images trains."""
    settings, session_factory = database
    hall = scenes.place_texture(390)
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, "One word for all").id
        graph.replace_graph(
            session,
            building_id,
            [graph.NodeSpec("hall", "Hall"), graph.NodeSpec("lift", "Lift")],
            [graph.EdgeSpec("hall", "lift", 5)],
        )
        items = [
            images.IngestItem(f"h{i}.jpg", scenes.encode_jpeg(view), "hall", f"w{i}", 1)
            for i, view in enumerate(scenes.sequence(hall, 91, 12))
        ]
        items.append(
            images.IngestItem(
                "l.jpg", scenes.encode_jpeg(scenes.view(scenes.place_texture(391), 92)[0]), "lift", "wl", 1
            )
        )
        images.ingest(session, settings, building_id, items)
    with pytest.raises(TooFewImages, match="each of the 30 visual words is in every one of the 13 images"):
        training.train_building(session_factory, settings, building_id, 30)
    with session_factory() as session:
        assert buildings.get_building(session, building_id).serving_index_id is None
    _, serving = training.train_building(session_factory, settings, building_id)
    assert (serving.map_index.inverted.idf > 0).any()


def test_an_update_built_on_an_index_that_no_longer_serves_is_refused(database, monkeypatch):
    """A full training that commits while an incremental update saves (after the update
    read the building, before it stored its version) keeps serving: the update is refused."""
    settings, session_factory = database
    building_id = _two_places_mapped(database, "Raced")
    _, serving = training.train_building(session_factory, settings, building_id, 200)
    with session_scope(session_factory) as session:
        images.ingest(
            session,
            settings,
            building_id,
            [
                images.IngestItem(
                    "a9.jpg", scenes.encode_jpeg(scenes.sequence(scenes.place_texture(0), 5, 1)[0]), "a", "w2", 0
                )
            ],
        )

    saving, raced = [], []
    real_get_building = training.get_building

    def read_then_raced(session, wanted_id):
        building = real_get_building(session, wanted_id)
        if saving and not raced:
            raced.append(True)
            training.train_building(session_factory, settings, building_id, 200)  # another process's commit
        return building

    def progress(fraction: float, message: str) -> None:
        if message == "saving":
            saving.append(True)

    monkeypatch.setattr(training, "get_building", read_then_raced)
    with pytest.raises(Conflict, match="changed during the update"):
        training.update_building(session_factory, settings, building_id, base=serving, progress=progress)
    assert raced
    with session_factory() as session:
        serving_id = session.get(Building, building_id).serving_index_id
        assert load_serving_index(session, building_id, serving_id).version == 2


def test_a_map_too_small_to_calibrate_says_to_map_more(database):
    settings, session_factory = database
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, "Two photos").id
        graph.replace_graph(session, building_id, [graph.NodeSpec("a", "A"), graph.NodeSpec("b", "B")], [])
        images.ingest(
            session,
            settings,
            building_id,
            [
                images.IngestItem(
                    f"{tag}.jpg", scenes.encode_jpeg(scenes.sequence(scenes.place_texture(p), 0, 1)[0]), tag
                )
                for p, tag in enumerate("ab")
            ],
        )
    _, serving = training.train_building(session_factory, settings, building_id, 200)
    state = buildings.confidence_state(serving.map_index.calibration)
    assert not state["fitted"] and state["answered"] == 0
    assert "map more images" in state["note"] and "older release" not in state["note"]


def _tiny_frame(place: int, view: int) -> bytes:
    return scenes.encode_png(scenes.view(scenes.place_texture(40 + place, (160, 120)), 100 * place + view)[0])


def _grid_480x360() -> np.ndarray:
    return np.array(
        [(x, y) for d in (16, 32) for y in range(d, 360 - d + 1, 24) for x in range(d, 480 - d + 1, 24)], np.float32
    )


def _photos_and_tiny_frames(database, name: str, photos: int, frames: int) -> tuple[int, list[int]]:
    """A building with ``photos`` 640 px photos of place b and ``frames`` 160x120 frames
    of place a; returns (building id, the frames' image ids)."""
    settings, session_factory = database
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, name).id
        graph.replace_graph(session, building_id, [graph.NodeSpec("a", "A"), graph.NodeSpec("b", "B")], [])
        big = [
            images.IngestItem(f"b{i}.jpg", scenes.encode_jpeg(view), "b", "wb", i)
            for i, view in enumerate(scenes.sequence(scenes.place_texture(7), 70, photos))
        ]
        small = [images.IngestItem(f"a{i}.png", _tiny_frame(0, i), "a", "wa", i) for i in range(frames)]
        stored = images.ingest(session, settings, building_id, big + small)
        return building_id, [r.image.id for r in stored[photos:]]


def test_training_describes_a_map_of_mostly_tiny_frames_on_the_grid(database):
    """Most images are tiny frames, so the index describes every image on the dense grid,
    the two 640 px photos too, and records how; an incremental update keeps the grid."""
    settings, session_factory = database
    building_id, _ = _photos_and_tiny_frames(database, "Tiny frames", photos=2, frames=3)
    _, serving = training.train_building(session_factory, settings, building_id, 30)
    config = serving.map_index.config
    assert (config["on_grid"], config["grid_images"], config["described_again"]) == (True, 3, 2)
    assert serving.map_index.grid_share == pytest.approx(3 / 5)
    # Every image is on the grid (all textured, so no point is dropped), the photos too.
    assert all(np.array_equal(k, _grid_480x360()) for k in serving.map_index.keypoints)
    # So every photo asked of this map is described on it too.
    assert serving.map_index.on_grid and localization.photo_recipe(serving, settings).on_grid

    with session_scope(session_factory) as session:
        images.ingest(session, settings, building_id, [images.IngestItem("a9.png", _tiny_frame(0, 9), "a", "wa", 9)])
    _, updated = training.update_building(session_factory, settings, building_id, base=serving)
    config = updated.map_index.config
    assert (config["on_grid"], config["grid_images"], config["described_again"]) == (True, 4, 0)
    assert updated.map_index.size == 6


def test_training_describes_the_tiny_frames_of_a_map_of_photos_at_detections(database):
    """Most images are 640 px photos: the index describes the tiny frame at detections
    like them (upscaled to 480 px), which is how a photo is described when asked of it;
    a tiny frame added by an incremental update is described so too."""
    settings, session_factory = database
    building_id, (tiny_id,) = _photos_and_tiny_frames(database, "Photos", photos=3, frames=1)
    _, serving = training.train_building(session_factory, settings, building_id, 30)
    config = serving.map_index.config
    assert (config["on_grid"], config["grid_images"], config["described_again"]) == (False, 1, 1)
    assert not localization.photo_recipe(serving, settings).on_grid

    def at_detections(data: bytes) -> np.ndarray:
        gray = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
        return features.extract(gray, images.feature_config(), on_grid=False).keypoints

    row = serving.map_index.row_of()[tiny_id]
    np.testing.assert_array_equal(serving.map_index.keypoints[row], at_detections(_tiny_frame(0, 0)))
    assert len(serving.map_index.keypoints[row]) != len(_grid_480x360())
    # The stored features stay as ingest made them: on the grid.
    with session_factory() as session:
        assert session.get(ImageFeatures, tiny_id).n_keypoints == len(_grid_480x360())

    with session_scope(session_factory) as session:
        added = images.ingest(
            session, settings, building_id, [images.IngestItem("a1.png", _tiny_frame(0, 1), "a", "wa", 1)]
        )
        added_id = added[0].image.id
    _, updated = training.update_building(session_factory, settings, building_id, base=serving)
    config = updated.map_index.config
    assert (config["on_grid"], config["grid_images"], config["described_again"]) == (False, 2, 1)
    row = updated.map_index.row_of()[added_id]
    np.testing.assert_array_equal(updated.map_index.keypoints[row], at_detections(_tiny_frame(0, 1)))


@pytest.mark.parametrize(
    "calibration,fitted,says",
    [
        ({"verified": {"weights": []}, "answered": {"verified": 900}, "right": {"verified": 700}}, True, None),
        ({"verified": {"weights": []}}, True, None),  # fitted before the counts were recorded
        ({}, False, "records no self-calibration answers"),
        ({"answered": {"verified": 12}, "right": {"verified": 5}}, False, "12 verified answers and a fit needs 20"),
        ({"answered": {"verified": 111}, "right": {"verified": 0}}, False, "one image of each place"),
        ({"answered": {"verified": 40}, "right": {"verified": 40}}, False, "all 40 of its verified"),
        # Exactly MIN_FIT_SAMPLES (20) answers are enough to try a fit: not "a fit needs 20".
        (
            {"answered": {"verified": 20}, "right": {"verified": 9}},
            False,
            "fitted no model on 20 verified answers, 9 of",
        ),
        ({"answered": {"verified": 40}, "right": {"verified": 39}}, False, "on 40 verified answers, 39 of them right"),
    ],
)
def test_the_confidence_state_says_why_no_model_was_fitted(calibration, fitted, says):
    state = buildings.confidence_state(calibration)
    assert state["fitted"] is fitted
    assert (state["answered"], state["right"]) == (
        (calibration.get("answered") or {}).get("verified"),
        (calibration.get("right") or {}).get("verified"),
    )
    if says is None:
        assert state["note"] is None
    else:
        assert state["note"].startswith("confidences come from a built-in model") and says in state["note"]


def test_retrain_advice_needs_more_than_the_changed_share() -> None:
    """``RETRAIN_CHANGED_SHARE`` (0.5) is a bound to exceed: 50 of 100 images changed since
    the full training is not yet advice, 51 is (3 added + 1 removed of 8 likewise not)."""

    def update(added: int, removed: int, at_full: int) -> dict:
        return {
            "mode": "incremental",
            "update": {
                "mode": "incremental",
                "images_at_full": at_full,
                "added_since_full": added,
                "removed_since_full": removed,
            },
        }

    at_half = buildings.retrain_advice(update(40, 10, 100))
    assert at_half[0] is False and at_half[1] is None and at_half[2]["changed_share"] == 0.5
    assert buildings.retrain_advice(update(3, 1, 8))[0] is False
    over = buildings.retrain_advice(update(41, 10, 100))
    assert over[0] is True and "51 images were added or removed" in over[1] and over[2]["changed_share"] == 0.51


def _put_graph(session_factory, building_id: int, steps: int, tags=("a", "b")) -> None:
    with session_scope(session_factory) as session:
        graph.replace_graph(
            session,
            building_id,
            [graph.NodeSpec(tag, tag.upper()) for tag in tags],
            [graph.EdgeSpec(tags[0], tags[1], steps)],
        )


def _kept_graph(session_factory, graphs: localization.GraphCache, building_id: int):
    with session_factory() as session:
        return graphs.graph(session, buildings.get_building(session, building_id))


def _building_with_a_graph(session_factory, name: str, steps: int) -> int:
    with session_scope(session_factory) as session:
        building_id = buildings.create_building(session, name).id
    _put_graph(session_factory, building_id, steps=steps)
    return building_id


def test_a_kept_graph_serves_until_the_stored_one_is_replaced(database):
    _, session_factory = database
    building_id = _building_with_a_graph(session_factory, "Kept", steps=10)
    graphs = localization.GraphCache()
    first = _kept_graph(session_factory, graphs, building_id)
    assert first.link("a", "b").steps == 10
    assert _kept_graph(session_factory, graphs, building_id) is first
    assert graphs.reads == 1
    # Another session (as another process would) replaces the graph: the next read sees it.
    _put_graph(session_factory, building_id, steps=25)
    assert _kept_graph(session_factory, graphs, building_id).link("a", "b").steps == 25
    assert graphs.reads == 2
    # A replacement that rolls back leaves the version, and so the kept graph, as it was.
    with pytest.raises(RuntimeError):
        with session_scope(session_factory) as session:
            graph.replace_graph(session, building_id, [graph.NodeSpec("a", "A")], [])
            raise RuntimeError("boom")
    assert _kept_graph(session_factory, graphs, building_id).link("a", "b").steps == 25
    assert graphs.reads == 2


def test_a_new_building_with_a_deleted_buildings_id_gets_its_own_graph(database):
    _, session_factory = database
    first_id = _building_with_a_graph(session_factory, "Old", steps=10)
    graphs = localization.GraphCache()
    assert _kept_graph(session_factory, graphs, first_id).link("a", "b").steps == 10
    with session_scope(session_factory) as session:
        buildings.delete_building(session, first_id)
    with session_scope(session_factory) as session:
        second_id = buildings.create_building(session, "New").id
    _put_graph(session_factory, second_id, steps=99, tags=("x", "y"))
    # SQLite hands the id out again; both buildings are then at graph version 1.
    kept = _kept_graph(session_factory, graphs, second_id)
    assert (kept.tags, kept.link("x", "y").steps) == (("x", "y"), 99)


def test_the_graph_cache_keeps_the_most_recently_used_buildings(database):
    _, session_factory = database
    ids = [_building_with_a_graph(session_factory, f"B{i}", steps=i + 1) for i in range(3)]
    graphs = localization.GraphCache(max_buildings=2)
    for i, building_id in enumerate(ids):
        assert _kept_graph(session_factory, graphs, building_id).link("a", "b").steps == i + 1
    assert graphs.reads == 3
    _kept_graph(session_factory, graphs, ids[2])  # still kept
    assert graphs.reads == 3
    _kept_graph(session_factory, graphs, ids[0])  # dropped as the least recently used
    assert graphs.reads == 4
    with pytest.raises(ValueError):
        localization.GraphCache(max_buildings=0)


@pytest.mark.parametrize(
    "nodes,edges,message",
    [
        ([graph.NodeSpec("a", " "), graph.NodeSpec("b", "B")], [], "nodes[0]: name must be a non-empty string"),
        ([graph.NodeSpec("a", "A"), graph.NodeSpec("b", "B", y=2.0)], [], "nodes[1]: x and y must be given together"),
        ([graph.NodeSpec(f"n{i}", "N") for i in range(graph.MAX_NODES + 1)], [], f"at most {graph.MAX_NODES} nodes"),
        (
            [graph.NodeSpec("a", "A"), graph.NodeSpec("b", "B")],
            [graph.EdgeSpec("a", "b", 1)] * (graph.MAX_EDGES + 1),
            f"at most {graph.MAX_EDGES} edges",
        ),
    ],
)
def test_replace_graph_refuses_what_load_graph_would(database, nodes, edges, message):
    """Every writer (HTTP, CLI, walks, archives) goes through replace_graph, so none can
    store a graph that the route, localize and training reads then refuse."""
    _, session_factory = database
    building_id = _building_with_a_graph(session_factory, "Checked", steps=10)
    with pytest.raises(InvalidGraph, match=re.escape(message)):
        with session_scope(session_factory) as session:
            graph.replace_graph(session, building_id, nodes, edges)
    with session_factory() as session:
        assert localization.load_graph(session, building_id).link("a", "b").steps == 10


def test_extend_graph_keeps_a_replacement_committed_after_the_caller_read_the_graph(database):
    # A walk's confirm reads the graph, a PUT /graph commits, then the confirm adds its new
    # place: built from the confirm's own read, the write undid the PUT (PostgreSQL).
    _, session_factory = database
    building_id = _building_with_a_graph(session_factory, "Extended", steps=3)
    with session_scope(session_factory) as confirm:
        seen, _ = graph.get_graph(confirm, building_id)
        assert [n.tag for n in seen] == ["a", "b"]
        with session_scope(session_factory) as upload:
            graph.replace_graph(
                upload,
                building_id,
                [graph.NodeSpec("a", "A"), graph.NodeSpec("b", "B"), graph.NodeSpec("c", "C")],
                [graph.EdgeSpec("a", "b", 3), graph.EdgeSpec("b", "c", 4)],
            )
        graph.extend_graph(confirm, building_id, [graph.NodeSpec("n", "New")], [graph.EdgeSpec("n", "a", 2)])
    with session_factory() as session:
        nodes, edges = graph.get_graph(session, building_id)
    assert [n.tag for n in nodes] == ["a", "b", "c", "n"]
    assert sorted((a, b, e.steps) for e, a, b in edges) == [("a", "b", 3), ("b", "c", 4), ("n", "a", 2)]


def test_a_graph_replaced_under_a_reader_is_read_again_whole(database):
    # Nodes and edges are two statements; a replacement committing between them gave edges
    # whose nodes were not read (a KeyError, 500). Here a replacement commits inside the read.
    from sqlalchemy import event

    _, session_factory = database
    building_id = _building_with_a_graph(session_factory, "Torn", steps=3)
    with session_factory() as reader:
        engine = reader.get_bind()
        replaced: list[bool] = []

        def between(connection, cursor, statement, parameters, context, executemany) -> None:
            if statement.startswith("SELECT edges.") and not replaced:
                replaced.append(True)
                with session_scope(session_factory) as writer:
                    graph.replace_graph(
                        writer,
                        building_id,
                        [graph.NodeSpec("a", "A"), graph.NodeSpec("z", "Z")],
                        [graph.EdgeSpec("a", "z", 9)],
                    )

        event.listen(engine, "before_cursor_execute", between)
        try:
            nodes, edges = graph.get_graph(reader, building_id)
        finally:
            event.remove(engine, "before_cursor_execute", between)
    assert replaced == [True]
    assert [n.tag for n in nodes] == ["a", "z"] and [(a, b, e.steps) for e, a, b in edges] == [("a", "z", 9)]


def test_a_graph_saved_on_a_building_deleted_meanwhile_is_not_found(database):
    _, session_factory = database
    with pytest.raises(NotFound, match="building 999 does not exist"), session_scope(session_factory) as session:
        graph.replace_graph(session, 999, [graph.NodeSpec("a", "A")], [])


def test_two_full_trainings_finishing_together_store_consecutive_versions(database, monkeypatch):
    # On PostgreSQL both read the same last version and one failed on the unique
    # (building, version), unless the building's row is held first; SQLite's write lock
    # always did that. The first training waits inside its last transaction for the
    # second to reach the same point, which the held row does not let it do.
    import threading

    settings, session_factory = database
    building_id = _two_places_mapped(database, "Twice")
    store = training._store_serving_record
    inside = threading.Semaphore(0)
    first = threading.Event()

    def meeting(*args, **kwargs):
        if not first.is_set():
            first.set()
            inside.acquire(timeout=3)  # the other one, if it can get this far meanwhile
        else:
            inside.release()
        return store(*args, **kwargs)

    monkeypatch.setattr(training, "_store_serving_record", meeting)
    outcomes: list = []

    def train() -> None:
        try:
            outcomes.append(training.train_building(session_factory, settings, building_id, 200)[0].version)
        except Exception as exc:  # noqa: BLE001 - the failure is what the test reports
            outcomes.append(exc)

    threads = [threading.Thread(target=train) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    assert sorted(outcomes, key=str) == [1, 2], outcomes
