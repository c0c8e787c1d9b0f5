"""services.walks without HTTP: segment parsing, the job on a real migrated database,
and the CLI's local mode (which runs the same request validation and job in-process)."""

from __future__ import annotations

import json

import pytest
from sqlalchemy import func, select

from app.cli import main as cli_main
from app.db import create_engine_from_url, create_session_factory, session_scope
from app.errors import Conflict, InvalidInput, NotTrained
from app.models import Image, Job, Walk, WalkUpload
from app.services import buildings, graph, jobs, walks
from app.serving import IndexRegistry
from tests.utils import scenes
from tests.vision.test_keyframes import synthetic_walk


def test_parse_segments_sorts_and_names_problems():
    parsed = walks.parse_segments(json.dumps([{"start_s": 4, "end_s": 9.5, "tag": "b"},
                                              {"start_s": 0, "end_s": 4, "tag": "a"}]))
    assert parsed == [walks.Segment(0.0, 4.0, "a"), walks.Segment(4.0, 9.5, "b")]
    assert walks.parse_segments(None) is None and walks.parse_segments("  ") is None
    bad = [
        ("nope", "not valid JSON"),
        ("{}", "non-empty JSON list"),
        ("[]", "non-empty JSON list"),
        ('[{"start_s": 0, "end_s": 1}]', "segments[0]"),
        ('[{"start_s": 0, "end_s": 1, "tag": "a", "extra": 1}]', "exactly"),
        ('[{"start_s": "0", "end_s": 1, "tag": "a"}]', "start_s must be a finite number"),
        ('[{"start_s": true, "end_s": 1, "tag": "a"}]', "start_s must be a finite number"),
        ('[{"start_s": -1, "end_s": 1, "tag": "a"}]', ">= 0"),
        ('[{"start_s": 2, "end_s": 2, "tag": "a"}]', "greater than"),
        ('[{"start_s": 0, "end_s": 1, "tag": ""}]', "tag must be"),
        ('[{"start_s": 0, "end_s": 3, "tag": "a"}, {"start_s": 2, "end_s": 4, "tag": "b"}]', "overlap"),
        ('[{"start_s": 0, "end_s": 1e999, "tag": "a"}]', "finite"),
    ]
    for raw, words in bad:
        with pytest.raises(InvalidInput, match=words.replace("[", r"\[").replace("]", r"\]")):
            walks.parse_segments(raw)


@pytest.fixture
def database(settings_factory):
    settings = settings_factory()
    engine = create_engine_from_url(settings.database_url)
    yield settings, create_session_factory(engine)
    engine.dispose()


def _count(factory, model) -> int:
    with factory() as session:
        return int(session.scalar(select(func.count()).select_from(model)))


def test_job_maps_a_frame_run_and_refuses_a_second_walk_meanwhile(database):
    settings, factory = database
    frames, _ = synthetic_walk()
    stills = [walks.Upload(f"f{i}.png", scenes.encode_png(f)) for i, f in enumerate(frames[::3])]
    registry = IndexRegistry()
    with session_scope(factory) as session:
        building_id = buildings.create_building(session, "Service Tower").id
        graph.replace_graph(session, building_id, [graph.NodeSpec("hall", "Hall")], [])
        walk = walks.create_walk(session, settings, registry, building_id, tag="hall", files=stills)
        walk_id, job_id = walk.id, walk.job_id
    assert walk.name == f"walk-{walk_id}"
    with session_scope(factory) as session:
        # One walk job per building at a time (the jobs table's one-active index).
        with pytest.raises(Conflict, match="already processing a walk"):
            walks.create_walk(session, settings, registry, building_id, tag="hall", files=stills[:1])
        with pytest.raises(NotTrained):
            walks.create_walk(session, settings, registry, building_id, mode="propose", files=stills[:1])
    context = jobs.JobContext(factory, settings, registry)
    result = walks.run_walk_job(context, jobs.JobSpec(job_id, walks.WALK, building_id, {"walk_id": walk_id}),
                                lambda fraction, message: None)
    assert result["frames_seen"] == len(stills) and 1 <= result["frames_kept"] < len(stills)
    assert _count(factory, Image) == result["stored"] and _count(factory, WalkUpload) == 0
    with factory() as session:
        assert session.get(Walk, walk_id).state == "stored"
        assert {i.content_type for i in session.scalars(select(Image))} == {"image/png"}
    # Running it again (e.g. a replayed job) finds the walk stored: it fails, stores nothing
    # more, and the walk stays stored.
    with pytest.raises(Conflict, match="is stored already"):
        walks.run_walk_job(context, jobs.JobSpec(job_id, walks.WALK, building_id, {"walk_id": walk_id}),
                           lambda fraction, message: None)
    assert _count(factory, Image) == result["stored"]
    with factory() as session:
        assert session.get(Walk, walk_id).state == "stored"


def test_a_walk_whose_job_died_can_be_deleted(database):
    settings, factory = database
    still = walks.Upload("a.jpg", scenes.encode_jpeg(scenes.place_texture(5)))
    with session_scope(factory) as session:
        building_id = buildings.create_building(session, "Crash Tower").id
        graph.replace_graph(session, building_id, [graph.NodeSpec("hall", "Hall")], [])
        walk = walks.create_walk(session, settings, IndexRegistry(), building_id, tag="hall", files=[still])
        walk_id, job_id = walk.id, walk.job_id
    with session_scope(factory) as session:
        session.get(Walk, walk_id).state = "processing"
        session.get(Job, job_id).state = "running"
    with session_scope(factory) as session, pytest.raises(Conflict, match="after the job finishes"):
        walks.delete_walk(session, building_id, walk_id)
    # A restart marks the dead job failed (the runner's own recovery); then the walk can go.
    runner = jobs.JobRunner(factory, jobs.JobContext(factory, settings, IndexRegistry()), {})
    assert runner.recover() == 1
    with session_scope(factory) as session:
        walks.delete_walk(session, building_id, walk_id)
    assert _count(factory, Walk) == 0 and _count(factory, WalkUpload) == 0


def test_cli_local_mode(tmp_path, database_factory, monkeypatch, capsys):
    url = database_factory("cli")
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", url)
    # Beating often enough to be seen in a short walk: a server on the same database must
    # not take the CLI's running job for an abandoned one.
    monkeypatch.setenv("WAYFINDER_JOB_HEARTBEAT_S", "0.02")
    folder = tmp_path / "frames"
    folder.mkdir()
    frames, _ = synthetic_walk()
    for i, frame in enumerate(frames[::4]):
        (folder / f"frame_{i:03d}.jpg").write_bytes(scenes.encode_jpeg(frame))
    graph_file = tmp_path / "graph.json"
    graph_file.write_text(json.dumps({"nodes": [{"tag": "hall", "name": "Hall"}], "edges": []}))
    manifest = tmp_path / "empty.csv"
    manifest.write_text("path,tag\n")
    assert cli_main(["import", "Local Tower", str(manifest), "--graph", str(graph_file)]) == 0
    capsys.readouterr()
    assert cli_main(["walk", str(folder), "--building", "Local Tower", "--tag", "hall"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["frames_seen"] == 28 and result["stored"] == result["frames_kept"] >= 1
    engine = create_engine_from_url(url)
    factory = create_session_factory(engine)
    with factory() as session:
        job = session.scalar(select(Job).where(Job.kind == "walk"))
        assert job.state == "succeeded" and job.result == result
        assert job.heartbeat_at > job.started_at
    engine.dispose()
    assert cli_main(["walk", str(folder), "--building", "Local Tower", "--tag", "nowhere"]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert cli_main(["walk", str(folder), "--building", "Local Tower"]) == 2
