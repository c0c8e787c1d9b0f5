"""The journey protocol's pure parts: the seeded journey generator and the off-route figures."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.evaluation.journeys import frame_pool, journey_split, make_journeys
from app.evaluation.manifest import ManifestRow
from app.evaluation.metrics import detection_delay, off_route_figures
from app.evaluation.replay import known_values
from app.navigation.graph import BuildingGraph

# A corridor a - b - c, a side room e off b, and d one floor up from c by elevator, then f
# one more floor up from d: a ride c -> d -> f passes d's hall; g is a walk from d.
NODES = [
    {"tag": "a", "name": "A", "floor": 0},
    {"tag": "b", "name": "B", "floor": 0},
    {"tag": "c", "name": "C", "floor": 0},
    {"tag": "e", "name": "E", "floor": 0},
    {"tag": "d", "name": "D", "floor": 1},
    {"tag": "f", "name": "F", "floor": 2},
    {"tag": "g", "name": "G", "floor": 1},
]
EDGES = [
    {"from": "a", "to": "b", "steps": 20},
    {"from": "b", "to": "c", "steps": 30},
    {"from": "b", "to": "e", "steps": 10},
    {"from": "c", "to": "d", "steps": 4, "via": "elevator"},
    {"from": "d", "to": "f", "steps": 4, "via": "elevator"},
    {"from": "d", "to": "g", "steps": 15},
]
GRAPH = BuildingGraph.from_spec(NODES, EDGES)


def rows(tags=("a", "b", "c", "e", "d", "f", "g"), frames=6) -> list[ManifestRow]:
    out = []
    for tag in tags:
        for walk in ("w1", "w2"):
            for frame in range(1, frames + 1):
                out.append(
                    ManifestRow(
                        path=Path(f"/x/{tag}-{walk}-{frame}.jpg"),
                        tag=tag,
                        walk=f"{tag}-{walk}",
                        frame=frame,
                        split="gallery" if frame % 2 else "query",
                        line=len(out) + 2,
                    )
                )
    return out


def test_the_variants_replay_query_frames_or_held_out_walks():
    data = rows()
    gallery, frames = journey_split(data, "stride")
    assert {r.split for r in gallery} == {"gallery"} and {r.split for r in frames} == {"query"}
    gallery, frames = journey_split(data, "heldout")
    assert {r.walk for r in frames} == {f"{t}-w1" for t in "abcdefg"}  # the tie goes to the smaller walk id
    assert not {r.path for r in frames} & {r.path for r in gallery}
    with pytest.raises(ValueError, match="unknown journey variant"):
        journey_split(data, "sideways")


def test_journeys_are_seeded_routes_with_consecutive_frames_and_noisy_steps():
    pool = frame_pool(journey_split(rows(), "stride")[1])
    journeys = make_journeys(GRAPH, pool, 30, seed=3, frames_per_place=2)
    assert journeys == make_journeys(GRAPH, pool, 30, seed=3, frames_per_place=2)
    assert journeys != make_journeys(GRAPH, pool, 30, seed=4, frames_per_place=2)
    for journey in journeys:
        assert journey.start != journey.destination and journey.left_at is None
        assert journey.sightings[0].tag == journey.start and journey.sightings[-1].tag == journey.destination
        assert journey.start_floor == GRAPH.place(journey.start).floor
        first = journey.sightings[0]
        assert (first.steps, first.floor_change) == (0, 0)
        for before, after in zip(journey.sightings, journey.sightings[1:]):
            if before.tag == after.tag:  # the next frame of the same walk, no motion
                assert (after.row.walk, after.row.frame) == (before.row.walk, before.row.frame + 2)
                assert (after.steps, after.floor_change) == (0, 0)
            else:
                link = GRAPH.link(before.tag, after.tag)
                if link is not None and link.via == "walk":
                    # 10 to 30 % over or under the link's steps
                    ratio = after.steps / link.steps
                    assert 0.7 - 0.03 <= ratio <= 1.3 + 0.03 and not 0.9 + 0.03 < ratio < 1.1 - 0.03
    # c -> f is one ride of two floors: no photo of d's hall, no steps
    rides = [
        (before, after)
        for journey in journeys
        for before, after in zip(journey.sightings, journey.sightings[1:])
        if (before.tag, after.tag) == ("c", "f")
    ]
    assert rides and all((after.steps, after.floor_change) == (0, 2) for _, after in rides)
    assert not any(s.tag == "d" for j in journeys if j.route[0] in "abce" and j.route[-1] == "f" for s in j.sightings)


def test_a_floor_change_at_a_place_without_frames_is_sent_without_a_photo():
    pool = frame_pool(journey_split(rows(tags=("a", "b", "c", "g")), "stride")[1])
    journeys = [j for j in make_journeys(GRAPH, pool, 20, seed=1) if j.route[0] in "ab" and j.route[-1] == "g"]
    assert journeys
    for journey in journeys:
        motion = [s for s in journey.sightings if s.row is None]
        assert [(s.tag, s.steps, s.floor_change) for s in motion] == [("d", 0, 1)]  # the ride, at once
        after = journey.sightings[journey.sightings.index(motion[0]) + 1]
        assert after.tag == "g" and after.floor_change == 0 and after.steps > 0  # then the walk


def test_a_stair_flight_sends_its_counted_steps_with_its_floor_change():
    # a - b on floor 0, a flight of 24 steps up to c on floor 1: a pedometer counts the flight.
    graph = BuildingGraph.from_spec(
        [
            {"tag": "a", "name": "A", "floor": 0},
            {"tag": "b", "name": "B", "floor": 0},
            {"tag": "c", "name": "C", "floor": 1},
        ],
        [{"from": "a", "to": "b", "steps": 10}, {"from": "b", "to": "c", "steps": 24, "via": "stairs"}],
    )
    pool = frame_pool(journey_split(rows(tags=("a", "c")), "stride")[1])
    journeys = make_journeys(graph, pool, 10, seed=2)
    assert {tuple(j.route) for j in journeys} == {("a", "b", "c"), ("c", "b", "a")}
    for journey in journeys:
        if journey.route[0] == "a":  # up: the walk and the flight come with the photo at c
            moved = next(s for s in journey.sightings if s.tag == "c")
            assert moved.floor_change == 1 and 0.7 * 34 - 1 <= moved.steps <= 1.3 * 34 + 1
        else:  # down: the flight is sent at once at b, which has no frames; then the walk
            moved = next(s for s in journey.sightings if s.tag == "b")
            assert moved.row is None and moved.floor_change == -1 and 0.7 * 24 - 1 <= moved.steps <= 1.3 * 24 + 1


def test_off_route_journeys_leave_for_a_neighbour_and_end_there():
    pool = frame_pool(journey_split(rows(), "stride")[1])
    journeys = make_journeys(GRAPH, pool, 40, seed=5, off_route_share=1.0)
    left = [j for j in journeys if j.left_at is not None]
    assert left  # every journey through b can leave for e, or for a or c
    for journey in left:
        off = journey.sightings[journey.left_at :]
        assert all(s.off_route for s in off) and not any(s.off_route for s in journey.sightings[: journey.left_at])
        assert off[0].tag not in journey.route
        assert GRAPH.link(journey.sightings[journey.left_at - 1].tag, off[0].tag) is not None
        assert off[0].steps > 0 and len({s.tag for s in off}) == 1
    assert not any(j.left_at is not None for j in make_journeys(GRAPH, pool, 40, seed=5, off_route_share=0.0))


def test_bad_generator_arguments_are_refused():
    pool = frame_pool(journey_split(rows(), "stride")[1])
    with pytest.raises(ValueError, match="two places"):
        make_journeys(GRAPH, {"a": pool["a"]}, 3)
    with pytest.raises(ValueError, match="off-route share"):
        make_journeys(GRAPH, pool, 3, off_route_share=1.5)
    lonely = BuildingGraph.from_spec(NODES, [])
    with pytest.raises(ValueError, match="found a route"):
        make_journeys(lonely, pool, 3)


def test_detection_delay_counts_from_the_first_observation_off_route():
    assert detection_delay([False, False, True, True], [False, False, False, True]) == 2
    assert detection_delay([False, True, True], [False, True, True]) == 1
    assert detection_delay([False, True], [True, False]) is None  # the alarm before leaving does not count
    assert detection_delay([False, False], [False, True]) is None
    figures = off_route_figures(
        [
            ([False, True, True, True], [False, False, False, True]),  # noticed after 3
            ([False, True], [False, True]),  # at once
            ([False, False, False], [False, True, False]),  # stayed on route: one false alarm
        ]
    )
    assert figures["off_route_journeys"] == 2
    assert figures["share_noticed_within"] == 0.5 and figures["share_never_noticed"] == 0.0
    assert figures["delays"] == {"1": 1, "3": 1}
    assert (figures["on_route_observations"], figures["false_alarms"]) == (5, 1)
    assert figures["false_alarm_share"] == pytest.approx(0.2)
    assert off_route_figures([])["share_noticed_within"] is None


def test_known_values():
    assert known_values("all") == ["start", "floor", "none"]
    assert known_values("none, start,none") == ["none", "start"]
    with pytest.raises(ValueError, match="--known"):
        known_values("everything")
