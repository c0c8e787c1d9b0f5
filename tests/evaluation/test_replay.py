"""``wayfinder eval --protocol journey`` end to end on a tiny synthetic building, in process."""

from __future__ import annotations

import json

import pytest

from app.cli import build_parser
from app.db import session_scope
from app.evaluation.journeys import frame_pool, make_journeys
from app.evaluation.manifest import ManifestRow
from app.evaluation.replay import KeptLocalize, Service, journey_graph, replay
from app.evaluation.runner import EvalOptions, InProcess, run_eval
from app.navigation.journey import JourneyConfig
from app.schemas.graph import GraphIn
from app.services.buildings import create_building
from app.services.graph import replace_graph, specs_of
from app.services.serving import IndexRegistry
from tests.evaluation.test_runner import FRAMES, write_dataset

# A corridor a - b - c with a side room e off b, and d one floor up from c by elevator.
NODES = [
    {"tag": "a", "name": "Room A", "floor": 0},
    {"tag": "b", "name": "Hall B", "floor": 0},
    {"tag": "c", "name": "Hall C", "floor": 0},
    {"tag": "e", "name": "Room E", "floor": 0},
    {"tag": "d", "name": "Room D", "floor": 1},
]
EDGES = [
    {"from": "a", "to": "b", "steps": 20},
    {"from": "b", "to": "c", "steps": 30},
    {"from": "b", "to": "e", "steps": 12},
    {"from": "c", "to": "d", "steps": 4, "via": "elevator"},
]


def test_stride_journeys_replay_through_the_service(tmp_path, settings_factory):
    manifest, graph = write_dataset(tmp_path / "data", {"nodes": NODES, "edges": EDGES})
    out = tmp_path / "out"
    result = run_eval(
        EvalOptions(
            manifest=manifest,
            graph=graph,
            protocol="journey",
            out=out,
            vocabulary_size=50,
            progress=False,
            settings=settings_factory(),
            journeys=6,
            seed=2,
            known="start,none",
            off_route_share=1.0,
            frames_per_place=2,
        ),
        out=lambda _: None,
    )
    for known in ("start", "none"):
        report = json.loads((out / known / "report.json").read_text())
        assert report["meta"]["known"] == known and report["meta"]["protocol"] == "journey"
        assert (out / known / "summary.md").exists() and (out / known / "reliability.png").exists()
        journey, photo = report["journey"], report["photo"]
        assert journey["answers"] == photo["answers"] == report["counts"]["questions"] > 0
        for key in ("place_top1", "share_localized", "precision_when_localized", "wrong_localized_share", "ece"):
            assert key in journey and key in photo
    top = json.loads((out / "report.json").read_text())
    assert set(top["journey"]) == {"start", "none"}
    summary = (out / "summary.md").read_text()
    assert "journey, start known" in summary and "single photo (same frames)" in summary

    start = result.extra["journey"]["start"]
    # Distinct synthetic places, the start known: every observation answers the right place.
    assert start["place_top1"] == 1.0 and start["wrong_localized_share"] == 0.0
    # Every journey right at every photo: no draw of journeys can say otherwise.
    assert start["intervals"]["place_top1"] == [1.0, 1.0]
    assert "95 % intervals" in summary and "100.0-100.0" in summary
    # Every journey that could leave its route did, and the service noticed at the first photo there.
    assert start["off_route_journeys"] >= 1
    assert start["share_noticed_within"] == 1.0 and start["delays"] == {"1": start["off_route_journeys"]}
    assert start["false_alarms"] == 0
    # Flagged exactly at the first photo off the route: the service then plans from there.
    records = result.extra["records"]["start"]
    first_off = {}
    for i, record in enumerate(records):
        if record.sighting.off_route:
            first_off.setdefault(record.journey, i)
    assert {i for i, r in enumerate(records) if r.flagged_off_route} == set(first_off.values())
    # One localize per distinct frame, whatever the number of replays.
    assert result.meta["counts"]["distinct_frames"] <= 2 * len(NODES) * FRAMES // 2


def test_the_journey_protocol_refuses_http_and_bad_options(tmp_path):
    manifest, graph = tmp_path / "m.csv", tmp_path / "g.json"
    with pytest.raises(ValueError, match="in process"):
        run_eval(EvalOptions(manifest=manifest, graph=graph, protocol="journey", url="http://localhost:1"))
    with pytest.raises(ValueError, match="--known"):
        run_eval(EvalOptions(manifest=manifest, graph=graph, protocol="journey", known="maybe"))


def test_the_cli_takes_the_journey_options():
    args = build_parser().parse_args(
        [
            "eval",
            "m.csv",
            "--protocol",
            "journey",
            "--journeys",
            "12",
            "--seed",
            "7",
            "--journey-variant",
            "heldout",
            "--known",
            "all",
            "--off-route-share",
            "0.5",
            "--frames-per-place",
            "2",
        ]
    )
    assert (args.protocol, args.journeys, args.seed, args.journey_variant) == ("journey", 12, 7, "heldout")
    assert (args.known, args.off_route_share, args.frames_per_place) == ("all", 0.5, 2)


def test_a_replay_on_kept_answers_needs_no_map_and_takes_the_filter_config(tmp_path, settings_factory):
    graph_doc = {"nodes": NODES, "edges": EDGES}
    frames = []
    for tag in ("a", "b", "c", "d"):
        for frame in (1, 2):
            path = tmp_path / f"{tag}-{frame}.jpg"
            path.write_bytes(b"never decoded: its answer is kept")
            frames.append(ManifestRow(path=path, tag=tag, walk=f"{tag}-w", frame=frame, line=len(frames) + 2))
    kept = {
        str(row.path): {
            "status": "uncertain",
            "tag": row.tag,
            "confidence": 0.9,
            "candidates": [{"tag": row.tag, "name": row.tag, "score": 1.0}],
            "photo": {"problems": []},
            "advice": None,
            "timings_ms": {"total": 1.0},
        }
        for row in frames
    }
    journeys = make_journeys(journey_graph(graph_doc), frame_pool(frames), 4, seed=3, frames_per_place=2)
    floor_of = {node["tag"]: node["floor"] for node in NODES}
    backend = InProcess(settings_factory(), progress=False)
    try:
        with session_scope(backend.session_factory) as session:
            building = create_building(session, "kept answers").id
            replace_graph(session, building, *specs_of(GraphIn.model_validate(graph_doc)))
        # No map is built or served: a photo whose answer were not kept would fail.
        service = Service(backend.settings, backend.session_factory, building, IndexRegistry())
        records, refused = replay(service, journeys, "none", floor_of, KeptLocalize(kept))
        assert not refused and len(records) == sum(s.row is not None for j in journeys for s in j.sightings)
        assert all(r.answer.correct for r in records if r.answer.status == "localized")
        assert sum(r.answer.status == "localized" for r in records) > len(records) // 2
        strict, _ = replay(
            service, journeys, "none", floor_of, KeptLocalize(kept), config=JourneyConfig(localized_at=1.0)
        )
        assert [r.answer.predicted_tag for r in strict if r.answer.status != "not_found"]
        assert not any(r.answer.status == "localized" for r in strict)
    finally:
        backend.close()
