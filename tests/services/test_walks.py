"""The walk services (walks, walk_job, walk_proposal, walk_confirm) without HTTP: segment parsing, the job on a
and the CLI's local mode (which runs the same request validation and job in-process)."""

from __future__ import annotations

import json

import pytest
from sqlalchemy import func, select

from app.cli import main as cli_main
from app.db import create_engine_from_url, create_session_factory, session_scope
from app.errors import Conflict, InvalidInput, NotTrained
from app.models import Image, Job, Node, Walk, WalkKeyframe, WalkUpload
from app.services import buildings, graph, jobs, walk_confirm, walk_job, walk_proposal, walks
from app.services.serving import IndexRegistry
from tests.utils import scenes
from tests.vision.test_keyframes import synthetic_walk


def test_parse_segments_sorts_and_names_problems():
    parsed = walks.parse_segments(
        json.dumps([{"start_s": 4, "end_s": 9.5, "tag": "b"}, {"start_s": 0, "end_s": 4, "tag": "a"}])
    )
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
        walk = walks.create_walk(session, settings, registry, building_id, walks.WalkRequest(tag="hall", files=stills))
        walk_id, job_id = walk.id, walk.job_id
    assert walk.name == f"walk-{walk_id}"
    with session_scope(factory) as session:
        # One walk job per building at a time (the jobs table's one-active index).
        with pytest.raises(Conflict, match="already processing a walk"):
            walks.create_walk(session, settings, registry, building_id, walks.WalkRequest(tag="hall", files=stills[:1]))
        with pytest.raises(NotTrained):
            walks.create_walk(
                session, settings, registry, building_id, walks.WalkRequest(mode="propose", files=stills[:1])
            )
    context = jobs.JobContext(factory, settings, registry)
    result = walk_job.run_walk_job(
        context, jobs.JobSpec(job_id, walks.WALK, building_id, {"walk_id": walk_id}), lambda fraction, message: None
    )
    assert result["frames_seen"] == len(stills) and 1 <= result["frames_kept"] < len(stills)
    assert _count(factory, Image) == result["stored"] and _count(factory, WalkUpload) == 0
    with factory() as session:
        assert session.get(Walk, walk_id).state == "stored"
        assert {i.content_type for i in session.scalars(select(Image))} == {"image/png"}
    # Running it again (e.g. a replayed job) finds the walk stored: it fails, stores nothing
    # more, and the walk stays stored.
    with pytest.raises(Conflict, match="is stored already"):
        walk_job.run_walk_job(
            context, jobs.JobSpec(job_id, walks.WALK, building_id, {"walk_id": walk_id}), lambda fraction, message: None
        )
    assert _count(factory, Image) == result["stored"]
    with factory() as session:
        assert session.get(Walk, walk_id).state == "stored"


def test_a_walk_whose_job_died_can_be_deleted(database):
    settings, factory = database
    still = walks.Upload("a.jpg", scenes.encode_jpeg(scenes.place_texture(5)))
    with session_scope(factory) as session:
        building_id = buildings.create_building(session, "Crash Tower").id
        graph.replace_graph(session, building_id, [graph.NodeSpec("hall", "Hall")], [])
        walk = walks.create_walk(
            session, settings, IndexRegistry(), building_id, walks.WalkRequest(tag="hall", files=[still])
        )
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
    # The building is made by an import of one still of the hall (a header alone is refused).
    (tmp_path / "still.jpg").write_bytes(scenes.encode_jpeg(scenes.place_texture(300)))
    manifest = tmp_path / "still.csv"
    manifest.write_text("path,tag\nstill.jpg,hall\n")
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


def test_parse_segments_limits_are_exact() -> None:
    """The documented bounds (1000 entries, tags of 1..200 visible characters) hold at the
    edge: one more entry or character is refused, a blank tag never names a place."""

    def entries(n: int, tag: str = "a") -> str:
        return json.dumps([{"start_s": i, "end_s": i + 1, "tag": tag} for i in range(n)])

    assert len(walks.parse_segments(entries(1000))) == 1000
    with pytest.raises(InvalidInput, match="the limit is 1000"):
        walks.parse_segments(entries(1001))
    assert walks.parse_segments(entries(1, "t" * 200))[0].tag == "t" * 200
    for tag in ("t" * 201, "   "):
        with pytest.raises(InvalidInput, match=r"segments\[0\]\.tag must be a non-empty string"):
            walks.parse_segments(entries(1, tag))


def _small_still(seed: int) -> bytes:
    return scenes.encode_jpeg(scenes.place_texture(seed, (160, 120)))


def test_create_walk_request_checks_at_their_edges(database) -> None:
    """Three stills at the default 1 fps span 0..2 s: a segment may start at 2.0 s (the
    last frame is in it) but not after; learn=propose with a tag is a 422 for the
    mapper, not "train first"; a blank name falls back to walk-<id>."""
    settings, factory = database
    assert settings.walk_frames_fps == 1.0
    stills = [walks.Upload(f"f{i}.jpg", _small_still(30 + i)) for i in range(3)]
    registry = IndexRegistry()
    with session_scope(factory) as session:
        building_id = buildings.create_building(session, "Edge Tower").id
        graph.replace_graph(session, building_id, [graph.NodeSpec("hall", "Hall")], [])
    late = [walks.Segment(2.01, 3.0, "hall")]
    with pytest.raises(InvalidInput, match=r"after the walk's end \(2\.00 s"), session_scope(factory) as session:
        walks.create_walk(session, settings, registry, building_id, walks.WalkRequest(segments=late, files=stills))
    with pytest.raises(InvalidInput, match="learn=propose takes an untagged"), session_scope(factory) as session:
        walks.create_walk(
            session, settings, registry, building_id, walks.WalkRequest(mode="propose", tag="hall", files=stills)
        )
    at_end = [walks.Segment(2.0, 3.0, "hall")]
    with session_scope(factory) as session:
        walk = walks.create_walk(
            session, settings, registry, building_id, walks.WalkRequest(segments=at_end, files=stills, name="  ")
        )
        assert walk.name == f"walk-{walk.id}"


def test_untagged_segments_skip_the_rest_and_each_keeps_its_first_frame(database) -> None:
    """Six near-identical frames (one scene, JPEG qualities differ; GIST barely moves):
    segments hall [0, 2) and lift [2, 4) without a walk tag. Frames 4 and 5 lie outside
    every segment and are skipped; lift's first frame is kept although it looks like hall's
    key frame, because a new place starts a new key-frame selection."""
    settings, factory = database
    scene = scenes.place_texture(41, (320, 240))
    stills = [walks.Upload(f"f{i}.jpg", scenes.encode_jpeg(scene, quality=80 + i)) for i in range(6)]
    registry = IndexRegistry()
    with session_scope(factory) as session:
        building_id = buildings.create_building(session, "Skip Tower").id
        graph.replace_graph(session, building_id, [graph.NodeSpec("hall", "Hall"), graph.NodeSpec("lift", "Lift")], [])
        segments = [walks.Segment(0.0, 2.0, "hall"), walks.Segment(2.0, 4.0, "lift")]
        walk = walks.create_walk(
            session, settings, registry, building_id, walks.WalkRequest(segments=segments, files=stills)
        )
        walk_id, job_id = walk.id, walk.job_id
    context = jobs.JobContext(factory, settings, registry)
    result = walk_job.run_walk_job(
        context, jobs.JobSpec(job_id, walks.WALK, building_id, {"walk_id": walk_id}), lambda fraction, message: None
    )
    assert result["frames_seen"] == 6 and result["frames_kept"] == 2
    assert [(s["tag"], s["frames_seen"], s["frames_kept"]) for s in result["segments"]] == [
        ("hall", 2, 1),
        ("lift", 2, 1),
    ]
    assert "outside_segments" not in result and "tagged" not in result
    with factory() as session:
        stored = session.execute(select(Image.order, Node.tag).join(Node, Node.id == Image.node_id)).all()
        assert sorted(stored) == [(0, "hall"), (2, "lift")]


def _proposed_walk(factory) -> tuple[int, int]:
    """A walk as the propose job leaves it: two proposed segments of one key frame each."""
    with session_scope(factory) as session:
        building_id = buildings.create_building(session, "Confirm Tower").id
        graph.replace_graph(session, building_id, [graph.NodeSpec("hall", "Hall")], [])
        segments = [
            {
                "index": i,
                "matched": False,
                "tag": None,
                "name": None,
                "keyframes": [i],
                "statuses": {},
                "start_s": float(i),
                "end_s": float(i + 1),
                "frames": 1,
                "confidence": 0.0,
            }
            for i in range(2)
        ]
        walk = Walk(
            building_id=building_id,
            name="trial",
            mode="propose",
            source="files",
            state="proposed",
            proposal={"segments": segments},
        )
        session.add(walk)
        session.flush()
        for i in range(2):
            session.add(
                WalkKeyframe(
                    walk_id=walk.id,
                    position=i,
                    frame=i,
                    timestamp_s=float(i),
                    segment=i,
                    filename=f"k{i}.jpg",
                    content=_small_still(70 + i),
                )
            )
        return building_id, walk.id


def test_confirm_refuses_bad_decisions_and_reports_skips(database) -> None:
    """Index == number of segments is out of range, a segment listed twice or a new place
    given twice is a 422 (nothing stored); an explicit skip is reported as "skip"."""
    settings, factory = database
    building_id, walk_id = _proposed_walk(factory)
    place = walk_confirm.NewPlaceSpec("annex", "Annex")
    bad = [
        ([walk_confirm.Decision(2, tag="hall")], r"segments\[0\]\.index 2 is not a proposed segment \(0\.\.1\)"),
        ([walk_confirm.Decision(0, tag="hall"), walk_confirm.Decision(0, skip=True)], "segment 0 is listed twice"),
        (
            [walk_confirm.Decision(0, new_place=place), walk_confirm.Decision(1, new_place=place)],
            "'annex' is given twice",
        ),
    ]
    for decisions, words in bad:
        with pytest.raises(InvalidInput, match=words), session_scope(factory) as session:
            walk_confirm.confirm_walk(session, settings, building_id, walk_id, decisions)
    assert _count(factory, Image) == 0
    with session_scope(factory) as session:
        walk = walk_confirm.confirm_walk(
            session,
            settings,
            building_id,
            walk_id,
            [walk_confirm.Decision(0, tag="hall"), walk_confirm.Decision(1, skip=True)],
        )
        assert [(s["action"], s["tag"], s["stored"]) for s in walk.result["segments"]] == [
            ("tag", "hall", 1),
            ("skip", None, 0),
        ]
    assert _count(factory, Image) == 1


def test_confirm_sets_edges_and_coordinates_in_one_graph_change(database) -> None:
    """An edge between two places already joined on foot takes the confirmed steps (no
    second edge); a new edge joins a new place; x/y land on the places named, others keep
    theirs; the graph's version counts up once. Bad edges and layouts are 422s naming them."""
    from app.errors import InvalidGraph
    from app.models import Building, Edge

    settings, factory = database
    building_id, walk_id = _proposed_walk(factory)
    with session_scope(factory) as session:
        graph.extend_graph(session, building_id, [graph.NodeSpec("lift", "Lift", x=5.0, y=5.0)], [])
        graph.extend_graph(session, building_id, [], [graph.EdgeSpec("lift", "hall", 10)])
        version = session.get(Building, building_id).graph_version
    annex = walk_confirm.NewPlaceSpec("annex", "Annex")
    skip_both = [walk_confirm.Decision(0, new_place=annex), walk_confirm.Decision(1, skip=True)]
    bad = [
        ([walk_confirm.EdgeDecision("hall", "attic", 3)], [], InvalidInput, r"edges\[0\]: 'attic' is not a node"),
        ([walk_confirm.EdgeDecision("hall", "hall", 3)], [], InvalidGraph, "two different nodes"),
        ([walk_confirm.EdgeDecision("hall", "annex", 0)], [], InvalidGraph, "steps must be > 0"),
        ([], [walk_confirm.PlaceXY("attic", 0, 0)], InvalidInput, r"layout\[0\]\.tag 'attic'"),
        ([], [walk_confirm.PlaceXY("hall", 0, 0), walk_confirm.PlaceXY("hall", 1, 1)], InvalidInput, "placed twice"),
    ]
    for edges, layout, error, words in bad:
        with pytest.raises(error, match=words), session_scope(factory) as session:
            walk_confirm.confirm_walk(session, settings, building_id, walk_id, skip_both, edges, layout)
    edges = [walk_confirm.EdgeDecision("hall", "lift", 14), walk_confirm.EdgeDecision("annex", "hall", 9)]
    layout = [walk_confirm.PlaceXY("hall", 0.0, 0.0), walk_confirm.PlaceXY("annex", 0.0, 6.3)]
    with session_scope(factory) as session:
        walk = walk_confirm.confirm_walk(session, settings, building_id, walk_id, skip_both, edges, layout)
        assert [(e["from"], e["to"], e["action"]) for e in walk.result["edges"]] == [
            ("hall", "lift", "updated"),
            ("annex", "hall", "added"),
        ]
    with factory() as session:
        assert session.get(Building, building_id).graph_version == version + 1
        nodes, joined = graph.get_graph(session, building_id)
        assert {n.tag: (n.x, n.y) for n in nodes} == {"hall": (0.0, 0.0), "lift": (5.0, 5.0), "annex": (0.0, 6.3)}
        assert sorted((a, b, e.steps) for e, a, b in joined) == [("annex", "hall", 9), ("lift", "hall", 14)]
        assert int(session.scalar(select(func.count()).select_from(Edge))) == 2


def test_the_proposal_reads_as_lines_and_as_a_graph_to_review() -> None:
    proposal = {
        "segments": [
            {"index": 0, "matched": True, "tag": "hall", "name": "Hall", "start_s": 0, "end_s": 3, "frames": 2},
            {"index": 1, "matched": False, "tag": None, "name": None, "start_s": 3, "end_s": 5, "frames": 1},
            {"index": 2, "matched": True, "tag": "lift", "name": "Lift", "start_s": 5, "end_s": 9, "frames": 3},
        ],
        "path": {
            "segments": [{"index": i, "x": 0.0, "y": 2.0 * i} for i in range(3)],
            "unsure": [[3.0, 3.5]],
        },
        "proposed_edges": [{"from": "hall", "to": "lift", "steps": 12, "turn": 88.0, "unsure": True}],
        "proposed_layout": [
            {"segment": 1, "tag": None, "x": 0.0, "y": 2.0},
            {"segment": 2, "tag": "lift", "x": 0.0, "y": 4.0},
        ],
    }
    lines = walk_proposal.proposal_lines(proposal)
    assert "edge hall -> lift: 12 steps, turn left 88 deg (unsure)" in lines
    assert any(line.startswith("segment 1: unmatched") for line in lines)
    assert lines[-1] == "unsure (frames lost): 3.0-3.5 s"
    document = walk_proposal.proposal_graph(proposal)
    assert document == {
        "nodes": [
            {"tag": "hall", "name": "Hall", "x": None, "y": None},
            {"tag": "segment-1", "name": "unmatched segment 1", "x": 0.0, "y": 2.0},
            {"tag": "lift", "name": "Lift", "x": 0.0, "y": 4.0},
        ],
        "edges": [{"from": "hall", "to": "lift", "steps": 12}],
    }
