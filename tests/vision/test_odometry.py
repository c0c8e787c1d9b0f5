"""Walk odometry on rendered corridors (``bench.corridor_world``), whose path we know.

Figures over many walks and frame rates are ``bench/odometry.py``'s; these tests check
each part with tolerances: a pure rotation, a step forward, a blank wall, the turn and
the edge lengths of a walk round a corner (at 2 frames a second, and at 1, where the
turn outruns the overlap), a walk that stops and looks around (no turn invented), and
the proposal's arithmetic on a hand-made track.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.errors import InvalidInput
from app.vision import features as feats
from app.vision import odometry
from bench.corridor_world import Corridor, Place, Stop, Walk, render_frame, render_walk

SIZE = (400, 300)
CONFIG = odometry.OdometryConfig()


@pytest.fixture(scope="module")
def corridor() -> Corridor:
    return Corridor([(0.0, 0.0), (0.0, 8.0), (-7.0, 8.0)], seed=21)


def _features(image: np.ndarray) -> feats.Features:
    return feats.extract(image, odometry._feature_config(CONFIG), on_grid=False)


def _intrinsics() -> odometry.Intrinsics:
    return odometry.default_intrinsics(*SIZE)


def test_default_intrinsics_span_the_field_of_view_across_the_long_side():
    k = odometry.default_intrinsics(1280, 720, 65.0)
    assert k.cx == 640 and k.cy == 360
    assert math.degrees(2 * math.atan(640 / k.focal_px)) == pytest.approx(65.0)
    assert odometry.default_intrinsics(720, 1280, 65.0).focal_px == pytest.approx(k.focal_px)  # portrait
    assert k.scaled(640, 360).focal_px == pytest.approx(k.focal_px / 2)


def test_a_turn_on_the_spot_is_a_rotation_of_the_right_size_and_sign(corridor):
    position = np.array([0.0, 3.0])
    a = render_frame(corridor, position, 90.0, -5.0, 0.0, 1.5, SIZE)
    b = render_frame(corridor, position, 110.0, -5.0, 0.0, 1.5, SIZE)  # 20 degrees to the left
    motion = odometry.relative_motion(_features(a), _features(b), _intrinsics())
    assert motion.kind == "rotation" and not motion.moving
    assert motion.yaw_degrees == pytest.approx(20.0, abs=1.5)
    back = odometry.relative_motion(_features(b), _features(a), _intrinsics())
    assert back.yaw_degrees == pytest.approx(-20.0, abs=1.5)


def test_a_step_forward_is_a_pose_with_no_turn(corridor):
    a = render_frame(corridor, np.array([0.0, 2.0]), 90.0, -5.0, 0.0, 1.5, SIZE)
    b = render_frame(corridor, np.array([0.0, 2.6]), 90.0, -5.0, 0.0, 1.5, SIZE)
    motion = odometry.relative_motion(_features(a), _features(b), _intrinsics())
    assert motion.kind == "pose" and motion.moving and motion.parallax > CONFIG.min_parallax
    assert abs(motion.yaw_degrees) < 1.5


def test_a_blank_frame_is_lost():
    blank = np.full((SIZE[1], SIZE[0]), 128, np.uint8)
    textured = render_frame(Corridor([(0.0, 0.0), (0.0, 5.0)], seed=3), np.zeros(2), 90.0, 0.0, 0.0, 1.5, SIZE)
    motion = odometry.relative_motion(_features(textured), _features(blank), _intrinsics())
    assert motion.kind == "lost" and motion.yaw_degrees == 0.0


def _follow(walk: Walk, fps: float) -> odometry.Track:
    times, frames = render_walk(walk, fps, SIZE)
    odometer = odometry.Odometer()
    for t, frame in zip(times, frames):
        odometer.feed(t, frame)
    return odometer.track()


def test_a_walk_round_a_corner_proposes_the_turn_and_the_edge_lengths(corridor):
    walk = Walk(corridor, seed=4)
    places = [Place("start", 0.0), Place("corner", 8.0), Place("end", corridor.length)]
    track = _follow(walk, 2.0)
    assert sum(p.kind == "lost" for p in track.pairs) <= 1
    # The walk's headings follow the truth to within a few degrees.
    truth = [walk.heading_at(t) for t in track.times_s]
    assert np.max(np.abs(track.headings_degrees - truth)) < 12.0
    visits = [odometry.Visit(a, b) for a, b, _ in walk.segments(places)]
    steps = round(corridor.length / 0.7)
    proposal = odometry.propose(track, visits, steps=steps, step_length_m=0.7)
    assert proposal.scale == "steps" and proposal.total_steps == pytest.approx(steps, abs=0.5)
    first, second = proposal.edges
    assert first.turn_degrees is None and second.turn_degrees == pytest.approx(90.0, abs=15.0)
    for edge, metres in zip(proposal.edges, (8.0, 7.0)):
        assert edge.steps * 0.7 == pytest.approx(metres, rel=0.2)
    # The layout turns left at the corner: start south of it, end west of it.
    start, bend, end = proposal.places
    assert bend.y - start.y > 5.0 and abs(bend.x - start.x) < 1.5
    assert bend.x - end.x > 4.0 and abs(bend.y - end.y) < 1.5


def test_standing_and_looking_around_invents_no_turn():
    corridor = Corridor([(0.0, 0.0), (0.0, 14.0)], seed=31)
    walk = Walk(corridor, stops=(Stop(7.0, 6.0, 70.0),), seed=5)
    track = _follow(walk, 2.0)
    kinds = [p.kind for p in track.pairs]
    assert kinds.count("rotation") >= 3  # the look around is bridged by rotations, not walked
    places = [Place("a", 0.0), Place("b", 7.0), Place("c", 14.0)]
    proposal = odometry.propose(track, [odometry.Visit(a, b) for a, b, _ in walk.segments(places)], steps=20)
    assert abs(proposal.edges[1].turn_degrees) < 15.0
    # Standing still does not count as walking: the two halves get about the same steps.
    assert proposal.edges[0].steps == pytest.approx(proposal.edges[1].steps, abs=2)
    assert proposal.moving_s < walk.duration_s - 4.0


def _pair(start: float, end: float, kind: str, yaw: float = 0.0) -> odometry.PairMotion:
    return odometry.PairMotion(start, end, kind, yaw, 100, 80, 0.1, np.eye(3))


def test_propose_shares_out_the_steps_and_lays_out_the_turn():
    # Ten seconds north, a quarter turn left on the spot, ten seconds west.
    pairs = [_pair(float(i), i + 1.0, "pose") for i in range(10)]
    pairs.append(_pair(10.0, 11.0, "rotation", 90.0))
    pairs += [_pair(float(i), i + 1.0, "pose") for i in range(11, 21)]
    track = odometry.track_of([float(i) for i in range(22)], pairs)
    assert track.moving_s[-1] == 20.0 and track.headings_degrees[-1] == 180.0
    visits = [odometry.Visit(0.0, 0.0), odometry.Visit(10.0, 11.0), odometry.Visit(21.0, 21.0)]
    proposal = odometry.propose(track, visits, steps=40, step_length_m=0.5)
    assert [e.steps for e in proposal.edges] == [20, 20]
    assert proposal.edges[1].turn_degrees == pytest.approx(90.0)
    assert [(p.x, p.y) for p in proposal.places] == [(0.0, 0.0), (0.0, 10.0), (-10.0, 10.0)]
    assert not any(e.unsure for e in proposal.edges)
    # Without a step count: the cadence (1.8 steps a second).
    assert [e.steps for e in odometry.propose(track, visits).edges] == [18, 18]
    with pytest.raises(InvalidInput, match="steps"):
        odometry.propose(track, visits, steps=0)


def test_a_slow_turn_is_measured_from_the_straight_walk_either_side_of_it():
    # Ten seconds north, a quarter turn over three seconds of walking (as a person turns), ten west.
    pairs = [_pair(float(i), i + 1.0, "pose") for i in range(10)]
    pairs += [_pair(float(i), i + 1.0, "pose", 30.0) for i in range(10, 13)]
    pairs += [_pair(float(i), i + 1.0, "pose") for i in range(13, 23)]
    track = odometry.track_of([float(i) for i in range(24)], pairs)
    visits = [odometry.Visit(0.0, 0.0), odometry.Visit(10.5, 12.5), odometry.Visit(23.0, 23.0)]
    # Windows a fixed second from the place would take in part of the turn (about 82 degrees).
    assert odometry.propose(track, visits).edges[1].turn_degrees == pytest.approx(90.0, abs=0.5)


def test_a_lost_pair_turns_at_its_neighbours_rate_and_is_unsure():
    pairs = [_pair(0.0, 1.0, "pose"), _pair(1.0, 2.0, "pose", 30.0), _pair(2.0, 3.0, "lost")]
    pairs += [_pair(3.0, 4.0, "pose", 30.0), _pair(4.0, 5.0, "pose")]
    track = odometry.track_of([0.0, 1.0, 2.0, 3.0, 4.0, 5.0], pairs)
    assert track.headings_degrees[-1] == pytest.approx(180.0)
    proposal = odometry.propose(track, [odometry.Visit(0, 0), odometry.Visit(5, 5)])
    assert proposal.edges[0].unsure and proposal.unsure_spans == ((2.0, 3.0),)


def test_a_lost_pair_inside_a_turn_between_textured_frames_is_swept_by_the_field_of_view():
    pairs = [_pair(0.0, 1.0, "pose"), _pair(1.0, 2.0, "pose", 30.0), _pair(2.0, 3.0, "lost")]
    pairs += [_pair(3.0, 4.0, "pose", 20.0), _pair(4.0, 5.0, "pose")]
    textured = [800] * 6
    out = odometry.swept(pairs, textured, 65.0)
    assert [p.kind for p in out] == ["pose", "pose", "swept", "pose", "pose"]
    assert out[2].yaw_degrees == pytest.approx(65.0)
    track = odometry.track_of([0.0, 1.0, 2.0, 3.0, 4.0, 5.0], out)
    assert track.headings_degrees[-1] == pytest.approx(90.0 + 30.0 + 65.0 + 20.0)
    proposal = odometry.propose(track, [odometry.Visit(0, 0), odometry.Visit(5, 5)])
    assert proposal.edges[0].unsure and proposal.unsure_spans == ((2.0, 3.0),)
    # A right turn, over two lost pairs: each turned by the field of view.
    right = [replace(p, yaw_degrees=-p.yaw_degrees) for p in pairs]
    right.insert(3, _pair(2.5, 3.0, "lost"))
    right[2] = replace(right[2], end_s=2.5)
    kinds_yaws = [(p.kind, p.yaw_degrees) for p in odometry.swept(right, [800] * 7, 65.0)]
    assert kinds_yaws[2:4] == [("swept", -65.0), ("swept", -65.0)]
    # Not a turn past the field of view: a blank frame, neighbours turning both ways, or none turning.
    assert odometry.swept(pairs, [800, 800, 800, 40, 800, 800], 65.0)[2].kind == "lost"
    both_ways = [*pairs[:3], replace(pairs[3], yaw_degrees=-20.0), pairs[4]]
    assert odometry.swept(both_ways, textured, 65.0)[2].kind == "lost"
    straight = [replace(p, yaw_degrees=0.0) for p in pairs]
    assert odometry.swept(straight, textured, 65.0)[2].kind == "lost"
    quick = [*pairs[:2], replace(pairs[2], end_s=2.2), *pairs[3:]]  # 65 degrees in 0.2 s: no person turns so fast
    assert odometry.swept(quick, textured, 65.0)[2].kind == "lost"


def test_a_corner_filmed_at_one_frame_a_second_is_closed_by_the_frame_before_the_loss(corridor):
    # A quarter turn in about 1.3 s: the frames either side of its middle share no view, but
    # the frame before them, further back, still sees the corridor ahead.
    walk = Walk(corridor, seed=4)
    track = _follow(walk, 1.0)
    kinds = [p.kind for p in track.pairs]
    assert "closed" in kinds and "lost" not in kinds and "swept" not in kinds
    places = [Place("start", 0.0), Place("corner", 8.0), Place("end", corridor.length)]
    visits = [odometry.Visit(a, b) for a, b, _ in walk.segments(places)]
    proposal = odometry.propose(track, visits, steps=round(corridor.length / 0.7), step_length_m=0.7)
    assert proposal.edges[1].turn_degrees == pytest.approx(90.0, abs=15.0)
    assert not any(e.unsure for e in proposal.edges)


def test_a_sharp_corner_filmed_at_one_frame_a_second_is_swept_and_unsure():
    # 135 degrees to the right in 2 s: the middle second turns past the 65-degree view.
    side = 6.0 / math.sqrt(2.0)
    corridor = Corridor([(0.0, 0.0), (0.0, 9.0), (side, 9.0 - side)], seed=41)
    walk = Walk(corridor, seed=1)
    track = _follow(walk, 1.0)
    assert [p.kind for p in track.pairs].count("swept") == 1
    places = [Place("start", 0.0), Place("corner", 9.0), Place("end", corridor.length)]
    visits = [odometry.Visit(a, b) for a, b, _ in walk.segments(places)]
    proposal = odometry.propose(track, visits, steps=round(corridor.length / 0.7), step_length_m=0.7)
    assert proposal.edges[1].turn_degrees == pytest.approx(-135.0, abs=15.0)
    assert proposal.edges[1].unsure and len(proposal.unsure_spans) == 1


def test_fit_layout_moves_the_walk_onto_known_places():
    walk = np.array([[0.0, 0.0], [0.0, 10.0], [-5.0, 10.0]])
    # The building's frame: the walk turned 90 degrees clockwise, doubled, shifted.
    building = np.array([[100.0, 50.0], [120.0, 50.0], [120.0, 60.0]])
    frame = odometry.fit_layout(walk, {0: tuple(building[0]), 2: tuple(building[2])})
    assert frame.scale == pytest.approx(2.0) and frame.rotation_degrees == pytest.approx(-90.0)
    assert frame.apply(walk) == pytest.approx(building)
    assert odometry.fit_layout(walk, {1: (0.0, 0.0)}).apply(walk)[1] == pytest.approx([0.0, 0.0])
    assert odometry.fit_layout(walk, {}).apply(walk)[0] == pytest.approx([0.0, 0.0])


def test_the_odometer_refuses_frames_it_cannot_follow():
    odometer = odometry.Odometer()
    frame = np.zeros((120, 160), np.uint8)
    assert odometer.feed(0.0, frame) and not odometer.feed(0.1, frame)  # too soon: skipped
    with pytest.raises(InvalidInput, match="160x120"):
        odometer.feed(1.0, np.zeros((100, 100), np.uint8))
    with pytest.raises(InvalidInput, match="focal_px"):
        odometry.Odometer(focal_px=-1.0)
    assert len(odometer.track()) == 1
