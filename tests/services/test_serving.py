"""IndexRegistry following the database: lazy loading, newer versions stored by another
process (two apps on one SQLite file), never going back, and the LRU bound."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from sqlalchemy import event, text

from app.db import create_engine_from_url, create_session_factory
from app.errors import NotFound, NotTrained, StorageUnavailable
from app.services.serving import IndexRegistry
from app.vision.map_index import MapIndex
from tests.conftest import build_trained, wait_for_job
from tests.utils import scenes


def _localize(client, building_id: int, info) -> dict:
    query, _ = scenes.view(info.textures[info.tags[1]], seed=4242)
    response = client.post(
        f"/v1/buildings/{building_id}/localize", files={"image": ("q.jpg", scenes.encode_jpeg(query), "image/jpeg")}
    )
    assert response.status_code == 200, response.text
    return response.json()


def _store_as_format_1(database_url: str, building_id: int) -> int:
    """Rewrite the building's one index as an older release stored it, without keypoints
    and match codes (format 1); returns its id."""
    engine = create_engine_from_url(database_url)
    with engine.begin() as connection:
        index_id, blob = connection.execute(
            text("SELECT id, blob FROM indexes WHERE building_id = :b"), {"b": building_id}
        ).one()
        assert MapIndex.carries_matching(blob)
        connection.execute(
            text("UPDATE indexes SET blob = :blob WHERE id = :i"),
            {"blob": MapIndex.without_matching(blob), "i": index_id},
        )
    engine.dispose()
    return index_id


def test_a_second_process_serves_what_the_first_trained_and_never_goes_back(
    settings_factory, make_client, admin_headers
):
    settings = settings_factory()
    # The replica runs no jobs: had its runner claimed the training, it would have served it from the start.
    replica_settings = settings.model_copy(update={"index_poll_s": 0.2, "run_jobs": False})
    with make_client(settings) as trainer, make_client(replica_settings) as replica:
        building_id, info = build_trained(trainer, admin_headers)
        assert replica.app.state.registry.peek(building_id) == (None, None)
        state = replica.get(f"/v1/buildings/{building_id}", headers=admin_headers).json()["index"]
        assert state["state"] == "ready" and "loads on the next localize request" in state["reason"]
        assert _localize(replica, building_id, info)["index_version"] == 1  # loaded on first use
        job = trainer.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 40}, headers=admin_headers)
        assert wait_for_job(trainer, job.json()["job_id"], admin_headers)["state"] == "succeeded"
        time.sleep(0.3)
        assert _localize(replica, building_id, info)["index_version"] == 2
        # The database pointing back at version 1 (say, a restored backup) must not make it go back.
        engine = create_engine_from_url(settings.database_url)
        with engine.begin() as connection:
            first = connection.execute(
                text("SELECT id FROM indexes WHERE building_id = :b AND version = 1"), {"b": building_id}
            ).scalar_one()
            connection.execute(
                text("UPDATE buildings SET serving_index_id = :i WHERE id = :b"), {"i": first, "b": building_id}
            )
        engine.dispose()
        time.sleep(0.3)
        assert _localize(replica, building_id, info)["index_version"] == 2


def test_at_most_max_loaded_indexes_stay_in_memory(settings_factory, make_client, admin_headers):
    settings = settings_factory()
    with make_client(settings) as client:
        a, info_a = build_trained(client, admin_headers, name="A")
        b, info_b = build_trained(client, admin_headers, name="B")
    with make_client(settings.model_copy(update={"max_loaded_indexes": 1})) as client:
        registry = client.app.state.registry
        assert registry.loaded_ids() == [b]  # at start: the most recently stored only
        assert _localize(client, a, info_a)["index_version"] == 1
        assert registry.loaded_ids() == [a]
        assert _localize(client, b, info_b)["index_version"] == 1
        assert registry.loaded_ids() == [b]
        assert _localize(client, a, info_a)["tag"] == _localize(client, a, info_a)["tag"]
        assert registry.loaded_ids() == [a]


def test_an_index_stored_without_match_codes_still_serves(settings_factory, make_client, admin_headers):
    """A format-1 index (from before the blob carried keypoints and match codes) loads
    from the images' features and answers exactly as the format-2 one."""
    settings = settings_factory()
    with make_client(settings) as client:
        building_id, info = build_trained(client, admin_headers)
        before = _localize(client, building_id, info)
    _store_as_format_1(settings.database_url, building_id)
    with make_client(settings) as client:
        after = _localize(client, building_id, info)
        assert client.app.state.registry.peek(building_id)[0].map_index.descriptors[0].dtype == np.float32
    assert after["status"] == before["status"] and after["tag"] == before["tag"]
    assert after["confidence"] == before["confidence"]
    assert [(m["image_id"], m["inliers"]) for m in after["matches"]] == [
        (m["image_id"], m["inliers"]) for m in before["matches"]
    ]


def test_a_format_1_index_still_loads_after_a_training_re_analysed_its_features(
    settings_factory, make_client, admin_headers, monkeypatch
):
    """A format-1 index is rebuilt from the images' stored features, which a full training
    after a feature-settings change overwrites before its k-means: had that training
    failed, or had another process loaded the index meanwhile, the old version could no
    longer be loaded. The training stores it whole (format 2) first."""
    from dataclasses import replace

    from app.services import images
    from app.services.serving import load_serving_index

    settings = settings_factory()
    with make_client(settings) as client:
        building_id, info = build_trained(client, admin_headers)
        before = _localize(client, building_id, info)
    old_id = _store_as_format_1(settings.database_url, building_id)
    # A server analysing at long side 480: every stored feature is now stale.
    with monkeypatch.context() as patched, make_client(settings) as client:
        patched.setattr(images, "FEATURES", replace(images.FEATURES, long_side=480))
        job = client.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 50}, headers=admin_headers)
        assert wait_for_job(client, job.json()["job_id"], admin_headers)["result"]["images_reanalysed"] == 6
        with client.app.state.session_factory() as session:
            old = load_serving_index(session, building_id, old_id)
        assert old.version == 1 and old.map_index.size == 6
    with make_client(settings) as client:  # serving version 1 again, from the stored blob
        with client.app.state.session_factory() as session, session.begin():
            session.execute(text("UPDATE buildings SET serving_index_id = :i"), {"i": old_id})
            session.execute(text("DELETE FROM indexes WHERE id != :i"), {"i": old_id})
    with make_client(settings) as client:
        after = _localize(client, building_id, info)
    assert (after["index_version"], after["tag"], after["confidence"]) == (1, before["tag"], before["confidence"])


def test_an_index_that_starts_serving_has_its_photo_graph_built_before_the_first_photo(
    settings_factory, make_client, admin_headers, monkeypatch
):
    from dataclasses import replace

    from app.services.serving import IndexRegistry
    from app.vision.localizer import PRESETS
    from app.vision.vocabulary import Quantizer

    settings = settings_factory()
    with make_client(settings) as client:
        building_id, info = build_trained(client, admin_headers)
        trained = client.app.state.registry.peek(building_id)[0]
        assert trained.map_index.quantizer._graph is not None  # swapped in by the training job
    with make_client(settings) as client:  # a restart: loaded at start-up, no photo asked yet
        loaded, _ = client.app.state.registry.peek(building_id)
        assert loaded.map_index.quantizer._graph is not None
    # Exact search for photos (the preset's query_ef_search=0) builds no graph.
    monkeypatch.setitem(PRESETS, "default", replace(PRESETS["default"], query_ef_search=0))
    with make_client(settings) as client:
        loaded, _ = client.app.state.registry.peek(building_id)
        assert loaded.map_index.quantizer._graph is None
        assert _localize(client, building_id, info)["tag"] == info.tags[1]
        assert loaded.map_index.quantizer._graph is None
    fresh = replace(loaded, map_index=replace(loaded.map_index, quantizer=Quantizer(loaded.map_index.centroids)))
    IndexRegistry().swap(building_id, fresh)
    assert fresh.map_index.quantizer._graph is None


class _InterruptedIndexReads:
    """Interrupts the next ``left`` reads of an index blob inside SQLite itself (its
    progress handler): what a database failing for a moment looks like to the registry."""

    def __init__(self, engine) -> None:
        self.left = 0
        event.listen(engine, "before_cursor_execute", self._before)

    def _before(self, connection, cursor, statement, parameters, context, executemany) -> None:
        raw = connection.connection.driver_connection
        if self.left and statement.startswith("SELECT indexes.blob"):
            self.left -= 1
            raw.set_progress_handler(lambda: 1, 1)
        else:
            raw.set_progress_handler(None, 1)


def _registry(database_url: str, **options) -> IndexRegistry:
    return IndexRegistry(create_session_factory(create_engine_from_url(database_url)), **options)


def _interruptible_registry(database_url: str, **options) -> tuple[IndexRegistry, _InterruptedIndexReads]:
    engine = create_engine_from_url(database_url)
    return IndexRegistry(create_session_factory(engine), **options), _InterruptedIndexReads(engine)


@pytest.mark.sqlite_only("interrupts the read through SQLite's progress handler")
def test_a_database_error_while_loading_is_tried_again_not_kept(settings_factory, make_client, admin_headers):
    settings = settings_factory()
    with make_client(settings) as client:
        building_id, _ = build_trained(client, admin_headers)
    registry, interrupt = _interruptible_registry(settings.database_url)
    interrupt.left = 1
    with pytest.raises(StorageUnavailable):
        registry.get(building_id)
    assert registry.unavailable_ids() == []  # not "damaged" for the rest of the process's life
    assert registry.get(building_id).version == 1


@pytest.mark.sqlite_only("interrupts the read through SQLite's progress handler")
def test_a_replica_keeps_serving_through_a_database_error_and_then_loads_the_newer_version(
    settings_factory, make_client, admin_headers
):
    settings = settings_factory()
    with make_client(settings) as trainer:
        building_id, _ = build_trained(trainer, admin_headers)
        registry, interrupt = _interruptible_registry(settings.database_url, poll_s=0.0)
        assert registry.get(building_id).version == 1
        job = trainer.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 40}, headers=admin_headers)
        assert wait_for_job(trainer, job.json()["job_id"], admin_headers)["state"] == "succeeded"
    interrupt.left = 1
    assert registry.get(building_id).version == 1
    assert registry.get(building_id).version == 2


def test_a_building_deleted_through_another_process_is_forgotten(settings_factory, make_client, admin_headers):
    settings = settings_factory()
    with make_client(settings) as deleter, make_client(settings) as replica:
        building_id, info = build_trained(deleter, admin_headers)
        assert _localize(replica, building_id, info)["index_version"] == 1
        assert replica.app.state.registry.loaded_ids() == [building_id]
        assert deleter.delete(f"/v1/buildings/{building_id}", headers=admin_headers).status_code == 204
        query, _ = scenes.view(info.textures[info.tags[1]], seed=4242)
        response = replica.post(
            f"/v1/buildings/{building_id}/localize", files={"image": ("q.jpg", scenes.encode_jpeg(query), "image/jpeg")}
        )
        assert response.status_code == 404
        assert replica.app.state.registry.loaded_ids() == []
    registry = _registry(settings.database_url)
    for _ in range(2):  # an id it never held is not marked as deleted: it may be created later
        with pytest.raises(NotTrained):
            registry.get(building_id + 1)


def test_an_index_that_finishes_loading_or_training_after_its_building_was_deleted_is_not_served(
    settings_factory, make_client, admin_headers
):
    settings = settings_factory()
    with make_client(settings) as client:
        building_id, _ = build_trained(client, admin_headers)
        late = client.app.state.registry.get(building_id)  # what a job or a loader has in hand
    registry = _registry(settings.database_url)
    registry.drop(building_id)
    assert registry.swap(building_id, late) is False
    assert registry.loaded_ids() == [] and registry.unavailable_ids() == []
    with pytest.raises(NotFound):
        registry.get(building_id)


def test_an_index_evicted_between_its_refresh_and_its_lookup_still_answers(
    settings_factory, make_client, admin_headers
):
    settings = settings_factory()
    with make_client(settings) as client:
        a, _ = build_trained(client, admin_headers, name="A")
        b, _ = build_trained(client, admin_headers, name="B")
    refreshed, resume = threading.Event(), threading.Event()

    class PausingRegistry(IndexRegistry):
        def _refresh(self, building_id):
            serving = super()._refresh(building_id)
            if threading.current_thread().name == "paused":
                refreshed.set()
                resume.wait(30)
            return serving

    engine = create_engine_from_url(settings.database_url)
    registry = PausingRegistry(create_session_factory(engine), max_loaded=1)
    assert registry.get(a).building_id == a
    answers: list = []
    thread = threading.Thread(target=lambda: answers.append(registry.get(a)), name="paused")
    thread.start()
    assert refreshed.wait(30)
    registry.get(b)  # loads b, which evicts a
    assert registry.loaded_ids() == [b]
    resume.set()
    thread.join(30)
    assert [s.building_id for s in answers] == [a]  # it was NotTrained: "no trained index yet"


def test_a_lookup_counts_as_a_use_for_the_lru_bound(settings_factory, make_client, admin_headers):
    """``max_loaded`` evicts the least recently *used* index: a building asked for a
    moment ago must outlive one only loaded earlier, or a busy building would be
    reloaded from the database again and again."""
    from dataclasses import replace

    settings = settings_factory()
    with make_client(settings) as client:
        building_id, _ = build_trained(client, admin_headers)
        serving = client.app.state.registry.get(building_id)
    registry = IndexRegistry(max_loaded=2)
    registry.swap(1, replace(serving, building_id=1))
    registry.swap(2, replace(serving, building_id=2))
    assert registry.get(1).building_id == 1  # 1 is now the most recently used
    registry.swap(3, replace(serving, building_id=3))
    assert registry.loaded_ids() == [1, 3]  # 2 went: loaded after 1, but not used since
    # A building marked unavailable serves again, and says so, once a new index swaps in.
    registry.mark_unavailable(1, "stored index 1 could not be loaded: damaged")
    assert registry.unavailable_ids() == [1]
    assert registry.swap(1, replace(serving, building_id=1)) is True
    assert registry.unavailable_ids() == [] and registry.peek(1)[1] is None


def test_a_replica_checks_for_newer_versions_every_poll_s_and_a_damaged_one_leaves_it_serving(
    settings_factory, make_client, admin_headers
):
    """A newer version is looked for only once ``poll_s`` has passed (not on every
    request), and a newer version that cannot be loaded does not make the building
    "unavailable" while the older version still serves it."""
    from sqlalchemy import update as sql_update

    from app.models import MapIndexRecord

    settings = settings_factory()
    now = [1000.0]
    with make_client(settings) as trainer:
        building_id, _ = build_trained(trainer, admin_headers)
        registry = _registry(settings.database_url, poll_s=60.0, clock=lambda: now[0])
        assert registry.get(building_id).version == 1
        job = trainer.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 40}, headers=admin_headers)
        assert wait_for_job(trainer, job.json()["job_id"], admin_headers)["state"] == "succeeded"
        now[0] += 59.9
        assert registry.get(building_id).version == 1  # not due yet
        now[0] += 0.1  # exactly poll_s since the last check: due
        assert registry.get(building_id).version == 2
        job = trainer.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 40}, headers=admin_headers)
        assert wait_for_job(trainer, job.json()["job_id"], admin_headers)["state"] == "succeeded"
        with trainer.app.state.session_factory() as session, session.begin():
            session.execute(
                sql_update(MapIndexRecord)
                .where(MapIndexRecord.building_id == building_id, MapIndexRecord.version == 3)
                .values(blob=b"not an index")
            )
    now[0] += 60.0
    assert registry.get(building_id).version == 2
    assert registry.unavailable_ids() == [] and registry.peek(building_id)[1] is None


def _damage_stored_indexes(client, building_id: int) -> None:
    """Overwrite every stored index of the building with bytes that are no index."""
    from sqlalchemy import update as sql_update

    from app.models import MapIndexRecord

    with client.app.state.session_factory() as session, session.begin():
        session.execute(
            sql_update(MapIndexRecord).where(MapIndexRecord.building_id == building_id).values(blob=b"not an index")
        )


def test_a_building_whose_index_was_unavailable_is_forgotten_when_deleted_elsewhere(
    settings_factory, make_client, admin_headers
):
    """Deleted through another process, a building is 404 here too, also when its
    stored index could not be loaded (not a lasting 409 "unavailable")."""
    from app.errors import IndexUnavailable

    settings = settings_factory()
    with make_client(settings) as client:
        building_id, _ = build_trained(client, admin_headers)
        _damage_stored_indexes(client, building_id)
        registry = _registry(settings.database_url)
        with pytest.raises(IndexUnavailable):
            registry.get(building_id)
        assert client.delete(f"/v1/buildings/{building_id}", headers=admin_headers).status_code == 204
    with pytest.raises(NotFound):
        registry.get(building_id)
    assert registry.unavailable_ids() == []


def test_a_damaged_index_whose_building_is_deleted_while_it_loads_leaves_nothing_behind(
    settings_factory, make_client, admin_headers
):
    """The delete lands once the registry has looked the building's index up and before the
    damaged blob fails to load (here: from the engine's own hook, at the look-up; PostgreSQL
    reads the blob on the driver's cursor, past SQLAlchemy's events). The failed load must
    not mark the deleted building unavailable: it would stay in ``/health``'s degraded list
    until a restart."""
    settings = settings_factory()
    with make_client(settings) as client:
        building_id, _ = build_trained(client, admin_headers)
        _damage_stored_indexes(client, building_id)
    engine = create_engine_from_url(settings.database_url)
    registry = IndexRegistry(create_session_factory(engine))

    def delete_meanwhile(connection, cursor, statement, parameters, context, executemany) -> None:
        if statement.startswith("SELECT buildings.id, buildings.serving_index_id"):
            registry.drop(building_id)

    event.listen(engine, "before_cursor_execute", delete_meanwhile)
    with pytest.raises(NotFound):
        registry.get(building_id)
    assert registry.unavailable_ids() == [] and registry.loaded_ids() == []
    engine.dispose()


def test_an_index_of_another_building_is_not_loaded_for_this_one(settings_factory, make_client, admin_headers):
    """A serving_index_id pointing at another building's record (a bad restore, a hand
    edit) must not make this building answer with the other building's places."""
    from app.services.serving import load_serving_index

    settings = settings_factory()
    with make_client(settings) as client:
        a, _ = build_trained(client, admin_headers, name="A")
        b, _ = build_trained(client, admin_headers, name="B")
        with client.app.state.session_factory() as session:
            index_of_a = load_serving_index(session, a, client.app.state.registry.get(a).index_id).index_id
            with pytest.raises(LookupError, match=f"index {index_of_a} does not exist"):
                load_serving_index(session, b, index_of_a)
