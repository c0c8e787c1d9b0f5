import pytest
from sqlalchemy import update

from app.models import ImageFeatures, MapIndexRecord
from app.services import jobs
from tests.conftest import build_trained, wait_for_job
from tests.utils import scenes


def test_train_then_building_is_ready(trained_building):
    client, building_id, info = trained_building
    job = info.job
    assert job["kind"] == "train" and job["building_id"] == building_id and job["progress"] == 1.0
    assert job["started_at"] and job["finished_at"] and job["error"] is None
    assert job["result"]["version"] == 1 and job["result"]["vocabulary_size"] == 50
    index = client.get(f"/v1/buildings/{building_id}", headers=info.headers).json()["index"]
    assert index["state"] == "ready" and index["version"] == 1
    assert index["n_images"] == 6 and index["vocabulary_size"] == 50 and index["trained_at"]
    serving = client.app.state.registry.get(building_id)
    assert sorted(serving.map_index.image_ids.tolist()) == sorted(sum(info.images.values(), []))


def test_index_survives_a_restart(settings_factory, make_client, admin_headers):
    settings = settings_factory()
    with make_client(settings) as client:
        building_id, info = build_trained(client, admin_headers)
        before = client.app.state.registry.get(building_id)
    with make_client(settings) as client:
        index = client.get(f"/v1/buildings/{building_id}", headers=admin_headers).json()["index"]
        assert index["state"] == "ready" and index["version"] == 1
        after = client.app.state.registry.get(building_id)
        assert after.map_index.image_ids.tolist() == before.map_index.image_ids.tolist()
        assert [w.tolist() for w in after.map_index.words] == [w.tolist() for w in before.map_index.words]


def test_retraining_swaps_to_a_new_version(trained_building):
    client, building_id, info = trained_building
    response = client.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 40}, headers=info.headers)
    job = wait_for_job(client, response.json()["job_id"], info.headers)
    assert job["state"] == "succeeded" and job["result"]["version"] == 2
    index = client.get(f"/v1/buildings/{building_id}", headers=info.headers).json()["index"]
    assert (index["version"], index["vocabulary_size"]) == (2, 40)


def test_default_vocabulary_size_is_chosen(app_client, admin_headers):
    building_id, info = build_trained(
        app_client, admin_headers, name="Default", n_places=2, views_per_place=1, vocabulary_size=None
    )
    assert info.job["result"]["vocabulary_size"] > 0


def test_a_vocabulary_larger_than_the_descriptors_is_reduced_and_the_job_says_so(app_client, admin_headers, caplog):
    with caplog.at_level("WARNING", logger="app.services.training"):
        _, info = build_trained(
            app_client, admin_headers, name="Huge words", n_places=2, views_per_place=1, vocabulary_size=200_000
        )
    result = info.job["result"]
    assert result["vocabulary_size"] == result["n_descriptors"] < 200_000
    assert result["notes"] == [
        f"vocabulary_size 200000 reduced to {result['n_descriptors']} words, one per descriptor: "
        "the images hold no more descriptors to fit words to"
    ]
    assert any(result["notes"][0] in record.getMessage() for record in caplog.records)


def test_a_vocabulary_the_descriptors_allow_has_no_note(trained_building):
    assert trained_building[2].job["result"]["notes"] == []


def test_too_few_images_is_409(app_client, admin_headers):
    building_id = app_client.post("/v1/buildings", json={"name": "Empty"}, headers=admin_headers).json()["id"]
    response = app_client.post(f"/v1/buildings/{building_id}/train", json={}, headers=admin_headers)
    assert response.status_code == 409 and response.json()["error"] == "too_few_images"
    assert app_client.post("/v1/buildings/999/train", headers=admin_headers).status_code == 404
    bad = app_client.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 0}, headers=admin_headers)
    assert bad.status_code == 422


def test_blank_images_have_no_descriptors_409(app_client, admin_headers):
    building_id = app_client.post("/v1/buildings", json={"name": "Blank"}, headers=admin_headers).json()["id"]
    app_client.put(
        f"/v1/buildings/{building_id}/graph", json={"nodes": [{"tag": "w", "name": "Wall"}]}, headers=admin_headers
    )
    import numpy as np

    files = [
        ("files", (f"{v}.png", scenes.encode_png(np.full((240, 320), v, np.uint8)), "image/png")) for v in (10, 200)
    ]
    uploaded = app_client.post(
        f"/v1/buildings/{building_id}/images", files=files, data={"tag": "w"}, headers=admin_headers
    )
    assert [i["keypoints"] for i in uploaded.json()["images"]] == [0, 0]
    response = app_client.post(f"/v1/buildings/{building_id}/train", headers=admin_headers)
    assert response.status_code == 409 and "no keypoints" in response.json()["detail"]


def test_second_training_while_queued_is_409(trained_building):
    client, building_id, info = trained_building
    runner = client.app.state.job_runner
    runner.stop()  # hold the worker so the first job stays queued
    first = client.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 30}, headers=info.headers)
    assert first.status_code == 202
    second = client.post(f"/v1/buildings/{building_id}/train", json={}, headers=info.headers)
    assert second.status_code == 409 and second.json()["job_id"] == first.json()["job_id"]
    queued = client.get(f"/v1/jobs/{first.json()['job_id']}", headers=info.headers).json()
    assert queued["state"] == "queued" and queued["started_at"] is None


def test_failed_training_keeps_the_previous_index_serving(trained_building):
    client, building_id, info = trained_building
    # Damage one image's stored features: the next training cannot read them.
    with client.app.state.session_factory() as session, session.begin():
        session.execute(
            update(ImageFeatures)
            .where(ImageFeatures.image_id == info.images[info.tags[0]][0])
            .values(descriptors=b"\x01\x02\x03")
        )
    response = client.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": 30}, headers=info.headers)
    job = wait_for_job(client, response.json()["job_id"], info.headers)
    assert job["state"] == "failed" and job["result"] is None
    assert "keypoints but" in job["error"] or "reshape" in job["error"]
    index = client.get(f"/v1/buildings/{building_id}", headers=info.headers).json()["index"]
    assert (index["state"], index["version"]) == ("ready", 1)
    # A further request works: the failure did not wedge the runner.
    assert client.post(f"/v1/buildings/{building_id}/train", json={}, headers=info.headers).status_code == 202


def test_damaged_stored_index_is_unavailable_after_restart(settings_factory, make_client, admin_headers):
    settings = settings_factory()
    with make_client(settings) as client:
        damaged, _ = build_trained(client, admin_headers, name="Damaged")
        healthy, _ = build_trained(client, admin_headers, name="Healthy")
        with client.app.state.session_factory() as session, session.begin():
            session.execute(
                update(MapIndexRecord).where(MapIndexRecord.building_id == damaged).values(blob=b"not an index")
            )
    with make_client(settings) as client:
        index = client.get(f"/v1/buildings/{damaged}", headers=admin_headers).json()["index"]
        assert index["state"] == "unavailable" and "could not be loaded" in index["reason"]
        assert client.get(f"/v1/buildings/{healthy}", headers=admin_headers).json()["index"]["state"] == "ready"


@pytest.mark.sqlite_only(
    "a server on SQLite fails jobs left running at its start; elsewhere a stale heartbeat "
    "re-queues them (tests/faults/test_workers.py)"
)
def test_queued_jobs_run_and_running_jobs_fail_after_restart(settings_factory, make_client, admin_headers):
    from app.db import session_scope

    settings = settings_factory()
    with make_client(settings) as client:
        building_id, _ = build_trained(client, admin_headers)
        # One active job per building is the rule, so the lost one belongs to another building.
        other_id = client.post("/v1/buildings", json={"name": "Other"}, headers=admin_headers).json()["id"]
        client.app.state.job_runner.stop()
        factory = client.app.state.session_factory
        with session_scope(factory) as session:
            lost = jobs.create_job(session, "train", other_id, {"vocabulary_size": 20})
            lost.state = "running"
            waiting = jobs.create_job(session, "train", building_id, {"vocabulary_size": 20})
            lost_id, waiting_id = lost.id, waiting.id
    with make_client(settings) as client:
        lost = client.get(f"/v1/jobs/{lost_id}", headers=admin_headers).json()
        assert lost["state"] == "failed" and lost["error"] == jobs.INTERRUPTED
        done = wait_for_job(client, waiting_id, admin_headers)
        assert done["state"] == "succeeded" and done["result"]["version"] == 2


def test_fabmap_detector_and_places_come_from_the_training_config(
    settings_factory, make_client, admin_headers, monkeypatch
):
    from app.services import training
    from app.vision.fabmap import FabMapConfig

    detector = FabMapConfig(p_z_given_e=0.5, p_z_given_not_e=0.01)
    monkeypatch.setattr(training, "TRAINING", training.TrainingConfig(fabmap=detector, fabmap_places="tag"))
    with make_client(settings_factory()) as client:
        building_id, _ = build_trained(client, admin_headers)
        index = client.app.state.registry.get(building_id).map_index
    assert index.fabmap.config.p_z_given_e == 0.5 and index.fabmap.config.p_z_given_not_e == 0.01
    assert index.config["fabmap"]["places"] == "tag" and index.fabmap_tags == ["place-0", "place-1", "place-2"]


def test_an_inverted_detector_model_is_refused():
    from app.services.training import TrainingConfig
    from app.vision.fabmap import FabMapConfig

    with pytest.raises(ValueError, match="p_z_given_not_e < p_z_given_e"):
        FabMapConfig(p_z_given_e=0.01, p_z_given_not_e=0.2)
    with pytest.raises(ValueError, match="fabmap_places"):
        TrainingConfig(fabmap_places="room")


def test_two_runners_on_one_database_claim_each_job_once(settings_factory):
    from app.db import create_engine_from_settings, create_session_factory, session_scope
    from app.services.jobs import JobRunner, create_job

    settings = settings_factory()
    factory = create_session_factory(create_engine_from_settings(settings))
    with session_scope(factory) as session:
        from app.models import Building

        session.add(Building(name="Queue"))
        session.flush()
        ids = [create_job(session, f"kind-{i}", None, {}).id for i in range(12)]
    # Four runners racing as four processes would: each claims until the queue is empty.
    import threading

    runners = [JobRunner(factory, None, {}) for _ in range(4)]
    barrier = threading.Barrier(len(runners))
    claimed: list[int] = []
    lock = threading.Lock()

    def drain(runner: JobRunner) -> None:
        barrier.wait()
        while (spec := runner._claim_next()) is not None:
            with lock:
                claimed.append(spec.id)

    threads = [threading.Thread(target=drain, args=(r,)) for r in runners]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    assert sorted(claimed) == ids  # every job claimed once, none twice


def test_claim_candidates_skip_rows_locked_by_another_runner_on_postgresql():
    from sqlalchemy.dialects import postgresql, sqlite

    from app.services.jobs import claim_candidates

    assert str(claim_candidates().compile(dialect=postgresql.dialect())).endswith("FOR UPDATE SKIP LOCKED")
    assert "FOR UPDATE" not in str(claim_candidates().compile(dialect=sqlite.dialect()))


def test_stale_running_jobs_are_queued_again_then_failed_after_three_runs(settings_factory):
    from datetime import timedelta

    from app.db import create_engine_from_settings, create_session_factory, session_scope
    from app.models import Building, Job, utcnow
    from app.services.jobs import INTERRUPTED, JobRunner, create_job

    factory = create_session_factory(create_engine_from_settings(settings_factory()))
    with session_scope(factory) as session:
        session.add(Building(name="Stale"))
        session.flush()
        old = utcnow() - timedelta(seconds=120)
        never_beat = create_job(session, "kind-a", None, {})
        never_beat.state, never_beat.started_at = "running", old
        silent = create_job(session, "kind-b", None, {"attempts": 3})
        silent.state, silent.started_at, silent.heartbeat_at = "running", old, old
        alive = create_job(session, "kind-c", None, {})
        alive.state, alive.started_at, alive.heartbeat_at = "running", old, utcnow()
        ids = never_beat.id, silent.id, alive.id
    runner = JobRunner(factory, None, {}, heartbeat_s=1.0, stale_s=60.0)
    assert runner.requeue_stale() == 2
    with session_scope(factory) as session:
        first, second, third = (session.get(Job, i) for i in ids)
        assert first.state == "queued" and first.params["attempts"] == 2 and first.started_at is None
        assert second.state == "failed" and second.error.startswith(INTERRUPTED) and "3 times" in second.error
        assert third.state == "running"  # its heartbeat is fresh: another worker is on it
    assert runner.requeue_stale() == 0


def test_a_stale_run_claimed_again_before_the_requeue_lands_is_left_running(settings_factory) -> None:
    """Between reading the stale jobs and re-queuing one, another runner may re-queue it and
    a worker claim it again (a new ``started_at``, a fresh heartbeat). The re-queue is for
    the run that went stale only: the new run keeps going, not queued under its worker."""
    from datetime import timedelta

    from sqlalchemy import event, update

    from app.db import create_engine_from_settings, create_session_factory, session_scope
    from app.models import Building, Job, utcnow
    from app.services.jobs import JobRunner, create_job

    settings = settings_factory()
    other_engine, engine = create_engine_from_settings(settings), create_engine_from_settings(settings)
    other = create_session_factory(other_engine)
    factory = create_session_factory(engine)
    with session_scope(factory) as session:
        session.add(Building(name="Claimed again"))
        session.flush()
        old = utcnow() - timedelta(seconds=120)
        job = create_job(session, "kind-a", None, {})
        job.state, job.started_at, job.heartbeat_at = "running", old, old
        job_id = job.id
    reclaimed_at = utcnow()
    fired: list[bool] = []

    def claimed_meanwhile(connection, cursor, statement, parameters, context, executemany) -> None:
        if statement.startswith("UPDATE jobs") and not fired:
            fired.append(True)
            with session_scope(other) as session:
                session.execute(
                    update(Job)
                    .where(Job.id == job_id)
                    .values(state="running", started_at=reclaimed_at, heartbeat_at=reclaimed_at)
                )

    event.listen(engine, "before_cursor_execute", claimed_meanwhile)
    assert JobRunner(factory, None, {}, heartbeat_s=1.0, stale_s=60.0).requeue_stale() == 0
    assert fired  # the case under test happened
    with session_scope(factory) as session:
        job = session.get(Job, job_id)
        assert job.state == "running" and job.started_at == reclaimed_at and "attempts" not in job.params
    engine.dispose()
    other_engine.dispose()


def test_jobs_are_claimed_in_creation_order_and_a_failed_one_says_failed(settings_factory) -> None:
    """The runner executes queued jobs oldest first (a training queued early must not
    wait behind later ones), and a job that fails reads "failed" everywhere, not "done"."""
    from app.db import create_engine_from_settings, create_session_factory, session_scope
    from app.models import Building, Job
    from app.services.jobs import JobRunner, create_job

    factory = create_session_factory(create_engine_from_settings(settings_factory()))
    with session_scope(factory) as session:
        session.add(Building(name="Order"))
        session.flush()
        ids = [create_job(session, f"kind-{i}", None, {}).id for i in range(3)]
    runner = JobRunner(factory, None, {}, heartbeat_s=0.5)
    first = runner._claim_next()
    assert first is not None and first.id == ids[0]
    runner._run(first)  # no handler for "kind-0"
    with session_scope(factory) as session:
        job = session.get(Job, ids[0])
        assert (job.state, job.message, job.error) == ("failed", "failed", "unknown job kind 'kind-0'")
        assert job.result is None and job.finished_at is not None
    assert [runner._claim_next().id for _ in range(2)] == ids[1:]


def test_a_running_training_blocks_image_deletion_and_a_second_training(trained_building) -> None:
    """While a training job runs (not only while it is queued) it reads the building's
    images: deleting one is a 409, and a second training is a 409 naming the running job."""
    from app.db import session_scope

    client, building_id, info = trained_building
    client.app.state.job_runner.stop()
    with session_scope(client.app.state.session_factory) as session:
        running = jobs.create_job(session, "train", building_id, {"vocabulary_size": 20})
        running.state = "running"
        job_id = running.id
    image_id = info.images[info.tags[0]][0]
    response = client.delete(f"/v1/buildings/{building_id}/images/{image_id}", headers=info.headers)
    assert response.status_code == 409 and f"job {job_id}" in response.json()["detail"]
    second = client.post(f"/v1/buildings/{building_id}/train", json={}, headers=info.headers)
    assert second.status_code == 409 and second.json()["job_id"] == job_id


def test_an_image_deleted_during_a_full_training_fails_it_and_stores_nothing(trained_building) -> None:
    """Training reads the images, then stores the index; one deleted in between (the CLI
    training beside a server) must not end up in the new index: Conflict, version 1 stays."""
    from sqlalchemy import select

    from app.db import session_scope
    from app.errors import Conflict
    from app.services.images import delete_image
    from app.services.serving import IndexRegistry
    from app.services.training import train_building

    client, building_id, info = trained_building
    factory, settings = client.app.state.session_factory, client.app.state.settings
    victim = info.images[info.tags[0]][0]

    def progress(fraction: float, message: str) -> None:
        if message == "saving":
            with session_scope(factory) as session:
                delete_image(session, IndexRegistry(), building_id, victim)

    with pytest.raises(Conflict, match=f"deleted during training \\(e.g. {victim}\\)"):
        train_building(factory, settings, building_id, vocabulary_size=30, progress=progress)
    with factory() as session:
        assert session.scalars(
            select(MapIndexRecord.version).where(MapIndexRecord.building_id == building_id)
        ).all() == [1]
