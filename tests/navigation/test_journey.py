"""The journey filter against brute-force enumeration on small graphs, and its properties."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from app.errors import InvalidInput, NotFound
from app.navigation.graph import BuildingGraph
from app.navigation.journey import (
    DEFAULT_CONFIG,
    UNMAPPED,
    JourneyConfig,
    PlaceSpace,
    at_place,
    from_mapping,
    learned_look_alikes,
    look_alike_key,
    observe,
    observe_floor,
    photo_likelihood,
    predict_floor_change,
    predict_steps,
    ranked,
    standstill_weight,
    to_mapping,
    uniform,
)

CONFIG = JourneyConfig()


def _graph() -> BuildingGraph:
    """Two floors: a corridor a-b-c on floor 0 with a one-way shortcut c->a, an elevator b-e,
    and d-e on floor 1; f has no known floor and hangs off c."""
    nodes = [
        {"tag": "a", "name": "A", "floor": 0, "x": 0.0, "y": 0.0},
        {"tag": "b", "name": "B", "floor": 0, "x": 10.0, "y": 0.0},
        {"tag": "c", "name": "C", "floor": 0, "x": 5.0, "y": 24.0},
        {"tag": "d", "name": "D", "floor": 1, "x": 10.0, "y": -30.0},
        {"tag": "e", "name": "E", "floor": 1, "x": 10.0, "y": 0.0},
        {"tag": "f", "name": "F"},
    ]
    edges = [
        {"from": "a", "to": "b", "steps": 10},
        {"from": "b", "to": "c", "steps": 25},
        {"from": "c", "to": "a", "steps": 12, "bidirectional": False},
        {"from": "b", "to": "e", "steps": 4, "via": "elevator"},
        {"from": "e", "to": "d", "steps": 30},
        {"from": "c", "to": "f", "steps": 7},
    ]
    return BuildingGraph.from_spec(nodes, edges)


def _paths(
    graph: BuildingGraph, source: str, target: str, walking: bool = False, rides_free: bool = False
) -> list[int]:
    """The steps of every simple directed path from source to target, by depth-first
    enumeration; ``walking``: without elevator links; ``rides_free``: an elevator link counts 0."""
    found: list[int] = []

    def walk(tag: str, seen: set[str], steps: int) -> None:
        if tag == target:
            found.append(steps)
            return
        for link in graph.links(tag):
            if link.target not in seen and not (walking and link.via == "elevator"):
                walk(
                    link.target,
                    seen | {link.target},
                    steps + (0 if rides_free and link.via == "elevator" else link.steps),
                )

    walk(source, {source}, 0)
    return found


def _mean_heading_factor(config: JourneyConfig, n: int = 4096) -> float:
    """The heading factor's mean over every direction, by the trapezoid rule (exact to
    rounding for a smooth periodic function)."""
    angles = [2 * math.pi * k / n for k in range(n)]
    mean = sum(math.exp(config.heading_kappa * (math.cos(a) - 1)) for a in angles) / n
    return config.heading_floor + (1 - config.heading_floor) * mean


def _heading_factor(graph: BuildingGraph, i: str, j: str, heading: float | None, config: JourneyConfig) -> float:
    if heading is None:
        return 1.0
    a, b = graph.place(i), graph.place(j)
    if not (a.has_position and b.has_position) or (a.x, a.y) == (b.x, b.y):
        return _mean_heading_factor(config)
    bearing = math.atan2(b.x - a.x, b.y - a.y)  # clockwise from north
    turn = bearing - math.radians(heading)
    return config.heading_floor + (1 - config.heading_floor) * math.exp(config.heading_kappa * (math.cos(turn) - 1))


def _brute_steps(
    graph: BuildingGraph, prior: dict[str, float], steps: int, config: JourneyConfig, heading: float | None = None
) -> dict[str, float]:
    """Every hypothesis (from i, to j, off the map or not) enumerated with its joint probability."""
    tags = list(graph.tags)
    width = config.step_error * steps + config.step_slack
    posterior = dict.fromkeys([*tags, UNMAPPED], 0.0)
    for i in tags:
        reachable = {j: min(_paths(graph, i, j, True)) for j in tags if _paths(graph, i, j, True)}
        weights = {
            j: math.exp(-((d - steps) ** 2) / (2 * width**2)) * _heading_factor(graph, i, j, heading, config)
            for j, d in reachable.items()
        }
        total = sum(weights.values())
        for j, w in weights.items():
            posterior[j] += prior[i] * (w / total) * (1 - config.leave_map)
        posterior[UNMAPPED] += prior[i] * config.leave_map
    for j in tags:
        posterior[j] += prior[UNMAPPED] * config.rejoin_map / len(tags)
    posterior[UNMAPPED] += prior[UNMAPPED] * (1 - config.rejoin_map)
    total = sum(posterior.values())
    return {tag: p / total for tag, p in posterior.items()}


def _vector(space: PlaceSpace, mapping: dict[str, float]) -> np.ndarray:
    return np.array([mapping.get(tag, 0.0) for tag in (*space.tags, UNMAPPED)])


def _prior(seed: int, space: PlaceSpace) -> np.ndarray:
    p = np.random.default_rng(seed).random(space.size)
    return p / p.sum()


@pytest.mark.parametrize("steps", [0, 1, 4, 10, 14, 23, 40, 77])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_steps_match_the_enumeration_of_every_path(steps, seed):
    graph = _graph()
    space = PlaceSpace(graph)
    prior = _prior(seed, space)
    got = predict_steps(space, prior, steps)
    if steps == 0:
        np.testing.assert_array_equal(got, prior)
        return
    expected = _brute_steps(graph, dict(zip((*space.tags, UNMAPPED), prior, strict=True)), steps, CONFIG)
    np.testing.assert_allclose(got, _vector(space, expected), rtol=0, atol=1e-9)


@pytest.mark.parametrize("heading", [0.0, 90.0, 200.0, -45.0])
@pytest.mark.parametrize("steps", [5, 12, 30])
def test_steps_with_a_heading_match_the_enumeration(steps, heading):
    graph = _graph()
    space = PlaceSpace(graph)
    prior = _prior(11, space)
    got = predict_steps(space, prior, steps, heading=heading)
    expected = _brute_steps(graph, dict(zip((*space.tags, UNMAPPED), prior, strict=True)), steps, CONFIG, heading)
    np.testing.assert_allclose(got, _vector(space, expected), rtol=0, atol=1e-9)


def test_a_heading_tells_two_places_equally_far_apart():
    # m in the middle of a corridor running west (w) to east (e), 10 steps each way.
    nodes = [
        {"tag": "w", "name": "W", "x": -10.0, "y": 0.0},
        {"tag": "m", "name": "M", "x": 0.0, "y": 0.0},
        {"tag": "e", "name": "E", "x": 10.0, "y": 0.0},
    ]
    edges = [{"from": "w", "to": "m", "steps": 10}, {"from": "m", "to": "e", "steps": 10}]
    space = PlaceSpace(BuildingGraph.from_spec(nodes, edges))
    blind = predict_steps(space, at_place(space, "m"), 10)
    assert blind[space.state("w")] == pytest.approx(blind[space.state("e")])
    east = predict_steps(space, at_place(space, "m"), 10, heading=90.0)
    assert east[space.state("e")] > 0.8 and east[space.state("w")] < 0.1
    with pytest.raises(InvalidInput, match="heading"):
        predict_steps(space, at_place(space, "m"), 10, heading=math.nan)


def test_steps_move_the_user_along_the_corridor_and_one_way_links_are_honoured():
    space = PlaceSpace(_graph())
    after = predict_steps(space, at_place(space, "a"), 10)
    assert ranked(space, after)[0].tag == "b"
    # From c, 12 steps reach a by the one-way shortcut; from a, c is 35 steps away.
    from_c = predict_steps(space, at_place(space, "c"), 12)
    assert from_c[space.state("a")] > 0.5
    from_a = predict_steps(space, at_place(space, "a"), 12)
    assert from_a[space.state("c")] < 1e-3


def test_an_elevator_is_not_walked():
    space = PlaceSpace(_graph())
    after = predict_steps(space, at_place(space, "b"), 4)  # the elevator b-e is 4 "steps" long
    assert after[space.state("e")] == 0.0


def test_a_count_off_by_twenty_percent_still_lands_on_the_right_place():
    space = PlaceSpace(_graph())
    for counted in (8, 12):  # 10 steps walked, counted 20 % under and over
        after = predict_steps(space, at_place(space, "a"), counted)
        assert ranked(space, after)[0].tag == "b"


def test_halfway_down_a_long_edge_either_end_is_as_likely():
    graph = BuildingGraph.from_spec(
        [{"tag": "x", "name": "X"}, {"tag": "y", "name": "Y"}], [{"from": "x", "to": "y", "steps": 40}]
    )
    space = PlaceSpace(graph)
    after = predict_steps(space, at_place(space, "x"), 20)
    assert after[space.state("x")] == pytest.approx(after[space.state("y")], abs=1e-12)


def test_an_elevator_up_one_floor_moves_the_belief_to_that_floor():
    space = PlaceSpace(_graph())
    after = predict_floor_change(space, at_place(space, "b"), 1)
    assert after[[space.state("d"), space.state("e")]].sum() == pytest.approx(1.0)
    # Two floors up there is nothing: the user is somewhere the map does not hold.
    assert predict_floor_change(space, at_place(space, "b"), 2)[space.unmapped] == pytest.approx(1.0)
    # Nor is there when the nearest place of the floor is further than any elevator ride.
    # (From a, the lift is 10 counted steps away and the ride counts none.)
    near = JourneyConfig(floor_change_reach=8.0)
    assert predict_floor_change(space, at_place(space, "a"), 1, config=near)[space.unmapped] == pytest.approx(1.0)
    assert predict_floor_change(space, at_place(space, "b"), 1, config=near)[space.state("e")] == pytest.approx(1.0)


@pytest.mark.parametrize("seed", range(5))
def test_saying_the_floor_restricts_the_belief_to_it(seed):
    space = PlaceSpace(_graph())
    prior = _prior(seed, space)
    after = observe_floor(space, prior, 1)
    assert after[[space.state(t) for t in ("a", "b", "c")]].sum() == 0.0
    # The enumeration: each state's prior times its likelihood (0, 1, 0.5 unknown, unmapped 1 of 2 floors).
    likelihood = {"a": 0, "b": 0, "c": 0, "d": 1, "e": 1, "f": CONFIG.unknown_floor_likelihood, UNMAPPED: 0.5}
    joint = {t: p * likelihood[t] for t, p in zip((*space.tags, UNMAPPED), prior, strict=True)}
    total = sum(joint.values())
    np.testing.assert_allclose(after, _vector(space, {t: p / total for t, p in joint.items()}), atol=1e-12)


def test_a_floor_the_belief_had_ruled_out_starts_again_on_that_floor():
    space = PlaceSpace(_graph())
    after = observe_floor(space, at_place(space, "a"), 1)
    assert after[space.state("d")] == pytest.approx(after[space.state("e")]) and after[space.state("d")] > 0.3
    assert after[space.state("a")] == 0.0


def test_a_photo_likelihood_is_bayes_rule():
    space = PlaceSpace(_graph())
    prior = _prior(7, space)
    likelihood = np.random.default_rng(8).random(space.size)
    after = observe(prior, likelihood)
    for k in range(space.size):
        assert after[k] == pytest.approx(prior[k] * likelihood[k] / float(np.dot(prior, likelihood)), abs=1e-12)
    with pytest.raises(InvalidInput):
        observe(at_place(space, "a"), np.where(np.arange(space.size) == space.state("a"), 0.0, 1.0))
    with pytest.raises(ValueError):
        observe(prior, np.full(space.size, np.nan))


@pytest.mark.parametrize("seed", range(10))
def test_every_update_keeps_a_distribution(seed):
    space = PlaceSpace(_graph())
    rng = np.random.default_rng(seed)
    belief = uniform(space)
    for _ in range(20):
        kind = rng.integers(4)
        if kind == 0:
            belief = predict_steps(space, belief, int(rng.integers(0, 60)))
        elif kind == 1:
            belief = predict_floor_change(space, belief, int(rng.choice([-1, 1])), int(rng.integers(0, 30)))
        elif kind == 2:
            belief = observe_floor(space, belief, int(rng.integers(0, 2)))
        else:
            belief = observe(belief, rng.random(space.size) + 1e-3)
        assert belief.shape == (space.size,) and belief.dtype == np.float64
        assert belief.sum() == pytest.approx(1.0, abs=1e-12) and np.all(belief >= 0)


def test_the_unmapped_state_leaks_in_while_walking_and_out_again():
    space = PlaceSpace(_graph())
    belief = at_place(space, "a")
    walked = predict_steps(space, belief, 10)
    assert walked[space.unmapped] == pytest.approx(CONFIG.leave_map)
    off = np.zeros(space.size)
    off[space.unmapped] = 1.0
    back = predict_steps(space, off, 10)
    assert back[space.unmapped] == pytest.approx(1 - CONFIG.rejoin_map)
    np.testing.assert_allclose(back[: space.unmapped], CONFIG.rejoin_map / len(space.tags))
    # Standing still moves nothing, and a floor change leaves the unmapped mass where it is.
    np.testing.assert_array_equal(predict_steps(space, off, 0), off)
    assert predict_floor_change(space, off, 1)[space.unmapped] == 1.0
    # Saying the floor cannot rule the unmapped state out.
    assert observe_floor(space, off, 0)[space.unmapped] == 1.0


def test_confirming_a_place_collapses_the_belief_and_the_mapping_form_round_trips():
    space = PlaceSpace(_graph())
    assert ranked(space, at_place(space, "d"))[0].tag == "d"
    assert ranked(space, at_place(space, "d"))[0].probability == 1.0
    with pytest.raises(NotFound):
        at_place(space, "nowhere")
    belief = predict_steps(space, uniform(space), 15)
    np.testing.assert_allclose(from_mapping(space, to_mapping(space, belief)), belief, atol=1e-15)
    # A tag the graph lost is dropped; nothing left is no idea at all.
    smaller = PlaceSpace(BuildingGraph.from_spec([{"tag": "a", "name": "A"}, {"tag": "z", "name": "Z"}], []))
    assert from_mapping(smaller, {"b": 0.5, "a": 0.25, UNMAPPED: 0.25}).tolist() == [0.5, 0.0, 0.5]
    np.testing.assert_array_equal(from_mapping(smaller, {"b": 1.0}), uniform(smaller))


def test_negative_steps_are_refused():
    space = PlaceSpace(_graph())
    with pytest.raises(InvalidInput, match="steps"):
        predict_steps(space, uniform(space), -1)


def test_all_pairs_reachability_agrees_with_the_enumeration():
    graph = _graph()
    space = PlaceSpace(graph)
    for i, j in itertools.product(graph.tags, repeat=2):
        paths = _paths(graph, i, j)
        assert space.distances_from(space.state(i)).get(space.state(j)) == (min(paths) if paths else None)
        on_foot = _paths(graph, i, j, walking=True)
        walked = space.distances_from(space.state(i), walking=True).get(space.state(j))
        assert walked == (min(on_foot) if on_foot else None)


def _walk_along_a_corridor(use_heading: bool, trials: int = 20) -> float:
    """The share of legs after which the likeliest place is the true one, for a user who
    walks an L-shaped corridor of 12 places (edges 8 to 25 steps) from its known start,
    the pedometer off by up to 30 % either way and the compass by 20 degrees (sd)."""
    rng = np.random.default_rng(5)
    lengths = rng.integers(8, 26, size=11)
    positions = [(0.0, 0.0)]
    for k, length in enumerate(lengths):
        x, y = positions[-1]
        positions.append((x + length, y) if k < 6 else (x, y + length))
    nodes = [{"tag": f"p{i}", "name": f"P{i}", "x": x, "y": y} for i, (x, y) in enumerate(positions)]
    edges = [{"from": f"p{i}", "to": f"p{i + 1}", "steps": int(n)} for i, n in enumerate(lengths)]
    space = PlaceSpace(BuildingGraph.from_spec(nodes, edges))
    right = legs = 0
    for _ in range(trials):
        belief = at_place(space, "p0")
        for here in range(11):
            (x0, y0), (x1, y1) = positions[here], positions[here + 1]
            counted = round(float(lengths[here]) * rng.uniform(0.7, 1.3))
            heading = math.degrees(math.atan2(x1 - x0, y1 - y0)) + rng.normal(0, 20)
            belief = predict_steps(space, belief, counted, heading=heading if use_heading else None)
            legs += 1
            right += ranked(space, belief, 1)[0].tag == f"p{here + 1}"
    return right / legs


def test_a_simulated_walk_is_followed_with_a_heading_and_lost_without_one():
    # Steps alone cannot tell forward from back on a corridor: the belief spreads both ways.
    assert _walk_along_a_corridor(use_heading=False) < 0.5
    assert _walk_along_a_corridor(use_heading=True) >= 0.9


def _tower(floors: int = 3) -> BuildingGraph:
    """``floors`` floors, each a lift, a stairwell and a hall between them (lift 15 steps from
    the hall, stairs 8), the lifts linked by an elevator and the stairwells by 20-step flights;
    ``u`` of no known floor hangs off hall-0, and hall-0 -> lift-0 is one way."""
    nodes = [{"tag": "u", "name": "U"}]
    edges = [{"from": "hall-0", "to": "u", "steps": 5}]
    for f in range(floors):
        nodes += [{"tag": f"{kind}-{f}", "name": f"{kind} {f}", "floor": f} for kind in ("lift", "stairs", "hall")]
        edges += [
            {"from": f"hall-{f}", "to": f"lift-{f}", "steps": 15, "bidirectional": f != 0},
            {"from": f"hall-{f}", "to": f"stairs-{f}", "steps": 8},
        ]
        if f:
            edges += [
                {"from": f"lift-{f - 1}", "to": f"lift-{f}", "steps": 4, "via": "elevator"},
                {"from": f"stairs-{f - 1}", "to": f"stairs-{f}", "steps": 20, "via": "stairs"},
            ]
    return BuildingGraph.from_spec(nodes, edges)


def _brute_counted_floor_change(
    graph: BuildingGraph, prior: dict[str, float], delta: int, steps: int
) -> dict[str, float]:
    """``predict_floor_change`` by enumeration: each place's targets on its floor plus
    ``delta``, weighted by the step kernel relative to the best, then the map's leaving."""
    config, tags = CONFIG, list(graph.tags)
    width = config.step_error * steps + config.step_slack
    moved = dict.fromkeys([*tags, UNMAPPED], 0.0)
    lost = 0.0
    for i in tags:
        floor = graph.place(i).floor
        if floor is None:
            moved[i] += prior[i]
            continue
        targets = {j: min(_paths(graph, i, j, rides_free=True)) for j in tags if graph.place(j).floor == floor + delta}
        targets = {j: d for j, d in targets.items() if d <= config.floor_change_reach}
        if not targets:
            lost += prior[i]
            continue
        logs = {j: -((d - steps) ** 2) / (2 * width * width) for j, d in targets.items()}
        top = max(logs.values())
        total = sum(math.exp(v - top) for v in logs.values())
        for j, v in logs.items():
            moved[j] += prior[i] * math.exp(v - top) / total
    if not steps:
        moved[UNMAPPED] = prior[UNMAPPED] + lost
    else:
        on_map, off_map = sum(prior[t] for t in tags) - lost, prior[UNMAPPED] + lost
        moved = {t: p * (1 - config.leave_map) + config.rejoin_map * off_map / len(tags) for t, p in moved.items()}
        moved[UNMAPPED] = config.leave_map * on_map + (1 - config.rejoin_map) * off_map
    total = sum(moved.values())
    return {tag: p / total for tag, p in moved.items()}


@pytest.mark.parametrize("delta, steps", [(1, 0), (-1, 0), (2, 0), (1, 20), (1, 28), (-2, 45), (2, 5), (-1, 60)])
@pytest.mark.parametrize("seed", [5, 6])
def test_a_floor_change_with_its_steps_matches_the_enumeration(delta, steps, seed):
    graph = _tower()
    space = PlaceSpace(graph)
    prior = _prior(seed, space)
    got = predict_floor_change(space, prior, delta, steps)
    expected = _brute_counted_floor_change(graph, dict(zip((*space.tags, UNMAPPED), prior, strict=True)), delta, steps)
    np.testing.assert_allclose(got, _vector(space, expected), rtol=0, atol=1e-9)


def test_a_long_elevator_ride_lands_at_the_lift_of_that_floor():
    # Twelve floors down from the lift: the ride counts no steps, so the user is at the lift
    # below, not spread over that floor's places by the ride's length.
    space = PlaceSpace(_tower(13))
    after = predict_floor_change(space, at_place(space, "lift-12"), -12)
    assert after[space.state("lift-0")] > 0.99
    # From the hall, the user walked to the lift first: the same lift below.
    assert predict_floor_change(space, at_place(space, "hall-12"), -12)[space.state("lift-0")] > 0.99
    # A floor the building does not have: off the map.
    assert predict_floor_change(space, at_place(space, "lift-12"), 1)[space.unmapped] == pytest.approx(1.0)


def test_stairs_counted_in_steps_and_as_a_floor_change_move_one_floor_not_two():
    space = PlaceSpace(_tower(4))
    after = predict_floor_change(space, at_place(space, "stairs-1"), 1, 20)
    # The 20 steps fit the flight up best (walking to the lift and riding counts 23).
    assert ranked(space, after, 1)[0].tag == "stairs-2"
    floor_2, floor_3 = ([space.state(f"{kind}-{f}") for kind in ("lift", "stairs", "hall")] for f in (2, 3))
    assert after[floor_2].sum() == pytest.approx(1 - CONFIG.leave_map)
    assert after[floor_3].sum() < 1e-9
    # The same climb sent as steps and then a floor change, one after the other, puts a third
    # of the belief a floor too high.
    twice = predict_floor_change(space, predict_steps(space, at_place(space, "stairs-1"), 20), 1)
    assert twice[floor_3].sum() > 0.25


def test_a_floor_change_of_zero_is_the_steps_alone():
    space = PlaceSpace(_tower())
    prior = _prior(7, space)
    np.testing.assert_allclose(predict_floor_change(space, prior, 0, 12), predict_steps(space, prior, 12))
    with pytest.raises(InvalidInput):
        predict_floor_change(space, prior, 1, -1)


def _twin_floors() -> PlaceSpace:
    """Two identical floors f1 and f2 (a hall and a room each, stairs between the halls) and a
    lobby of its own."""
    nodes = [{"tag": f"f{k}/{kind}", "name": f"{kind} {k}", "floor": k} for k in (1, 2) for kind in ("hall", "room")]
    nodes.append({"tag": "lobby", "name": "Lobby", "floor": 1})
    edges = [
        {"from": "f1/hall", "to": "f1/room", "steps": 8},
        {"from": "f2/hall", "to": "f2/room", "steps": 8},
        {"from": "f1/hall", "to": "f2/hall", "steps": 20, "via": "stairs"},
        {"from": "f1/hall", "to": "lobby", "steps": 15},
    ]
    return PlaceSpace(BuildingGraph.from_spec(nodes, edges))


UNCAPPED = JourneyConfig(
    photo_power=1.0, localized_ratio=1e9, uncertain_ratio=1e9, look_alike_share=0.0, localized_look_alike_share=0.0
)


@pytest.mark.parametrize("confidence", [0.25, 0.6, 0.9])
def test_an_uncapped_confidence_is_the_belief_it_gives_under_an_even_prior(confidence):
    space = _twin_floors()
    even = np.append(np.full(len(space.tags), 1.0 / len(space.tags)), 0.0)
    likelihood = photo_likelihood(space, "localized", "f1/room", confidence, config=UNCAPPED)
    after = observe(even, likelihood)
    assert after[space.state("f1/room")] == pytest.approx(confidence, abs=1e-12)
    # The other places stay alike: the answer says nothing among them.
    others = [after[space.state(t)] for t in space.tags if t != "f1/room"]
    assert max(others) == pytest.approx(min(others), abs=1e-12)


def test_the_status_caps_the_ratio_and_the_power_tempers_it():
    space = _twin_floors()
    n = len(space.tags)
    config = JourneyConfig(
        photo_power=0.5, localized_ratio=15.0, uncertain_ratio=3.0, look_alike_share=0.0, localized_look_alike_share=0.0
    )
    # 0.999 is taken at 0.99: (0.99 * 4 / 0.01) ** 0.5 = 19.9, capped at 15.
    sure = photo_likelihood(space, "localized", "f1/room", 0.999, config=config)
    assert sure[space.state("f1/room")] == pytest.approx(15.0) and sure[space.state("lobby")] == 1.0
    unsure = photo_likelihood(space, "uncertain", "f1/room", 0.999, config=config)
    assert unsure[space.state("f1/room")] == pytest.approx(3.0)
    low = photo_likelihood(space, "localized", "f1/room", 0.2, config=config)
    assert low[space.state("f1/room")] == pytest.approx((0.2 * (n - 1) / 0.8) ** 0.5)
    # Never below 1: a low confidence does not count against its own place.
    assert photo_likelihood(space, "uncertain", "f1/room", 0.01, config=config)[space.state("f1/room")] == 1.0


def test_a_photo_cannot_tell_identical_floors_apart():
    space = _twin_floors()
    assert look_alike_key("f2/hall") == "hall" and look_alike_key("lobby") == "lobby"
    assert [space.tags[j] for j in space.look_alikes[space.state("f1/hall")]] == ["f2/hall"]
    config = JourneyConfig(
        photo_power=1.0,
        localized_ratio=100.0,
        uncertain_ratio=100.0,
        look_alike_share=0.5,
        localized_look_alike_share=0.25,
    )
    likelihood = photo_likelihood(space, "uncertain", "f1/hall", 0.99, config=config)
    assert likelihood[space.state("f1/hall")] == pytest.approx(100.0)
    assert likelihood[space.state("f2/hall")] == pytest.approx(10.0)
    assert likelihood[space.state("f1/room")] == likelihood[space.state("lobby")] == 1.0
    # A localized answer keeps more of its floor: its look-alike gets a smaller share.
    sure = photo_likelihood(space, "localized", "f1/hall", 0.99, config=config)
    assert sure[space.state("f2/hall")] == pytest.approx(100.0**0.25)
    # The defaults: an uncertain answer's look-alike is almost as likely as its place,
    # which wins a tie.
    unsure = photo_likelihood(space, "uncertain", "f1/hall", 0.6)
    assert unsure[space.state("f1/hall")] > 1.0
    assert unsure[space.state("f2/hall")] == pytest.approx(unsure[space.state("f1/hall")] ** 0.95)
    assert ranked(space, observe(uniform(space), unsure), 1)[0].tag == "f1/hall"
    # Told the floor, the look-alike of the other floor is the answer.
    belief = observe_floor(space, uniform(space), 2)
    belief = observe(belief, photo_likelihood(space, "uncertain", "f1/hall", 0.99, config=config))
    assert ranked(space, belief, 1)[0].tag == "f2/hall"


def test_look_alikes_are_learned_from_the_walks_the_map_took_for_a_place():
    space = _twin_floors()
    # New walks of the lobby were taken for f1/room twice, of f2/hall for f1/room once.
    confusions = {"f1/room": {"lobby": 2, "f2/hall": 1}, "f1/hall": {"f2/hall": 5}, "gone": {"lobby": 9}}
    learned = learned_look_alikes(space, confusions)
    tags = [[space.tags[j] for j in alikes] for alikes in learned]
    # Once makes a look-alike (the default), of the place named only; the tag names' stay.
    assert tags[space.state("f1/room")] == ["f2/hall", "f2/room", "lobby"]
    assert tags[space.state("lobby")] == [] and tags[space.state("f2/hall")] == ["f1/hall"]
    assert tags[space.state("f1/hall")] == ["f2/hall"]
    assert all(alikes.dtype == np.int64 for alikes in learned)
    twice = learned_look_alikes(space, confusions, JourneyConfig(probe_look_alike_count=2))
    assert [space.tags[j] for j in twice[space.state("f1/room")]] == ["f2/room", "lobby"]
    # Off (infinite count) or no confusions: the tag names' look-alikes alone.
    off = learned_look_alikes(space, confusions, JourneyConfig(probe_look_alike_count=math.inf))
    assert [list(a) for a in off] == [list(a) for a in space.look_alikes]
    assert [list(a) for a in learned_look_alikes(space, None)] == [list(a) for a in space.look_alikes]
    # A photo that named f1/room now counts for the lobby as for a look-alike.
    config = JourneyConfig(uncertain_ratio=100.0, look_alike_share=0.5)
    likelihood = photo_likelihood(space, "uncertain", "f1/room", 0.99, config=config, look_alikes=learned)
    assert likelihood[space.state("lobby")] == pytest.approx(10.0)
    assert photo_likelihood(space, "uncertain", "f1/room", 0.99, config=config)[space.state("lobby")] == 1.0
    # A localized answer cleared its place's look-alike inlier floor: the learned ones do not count.
    sure = photo_likelihood(space, "localized", "f1/room", 0.99, config=config, look_alikes=learned)
    assert sure[space.state("lobby")] == 1.0 and sure[space.state("f2/room")] > 1.0


def test_a_photo_found_nowhere_makes_the_unmapped_state_likelier():
    space = _twin_floors()
    for tag in (None, "not-a-place"):
        likelihood = photo_likelihood(space, "not_found", tag, 0.0)
        assert likelihood[space.unmapped] == DEFAULT_CONFIG.not_found_ratio
        assert np.all(likelihood[: space.unmapped] == 1.0)


def test_a_photo_found_nowhere_still_points_at_its_best_candidate_and_its_look_alikes():
    space = _twin_floors()
    config = JourneyConfig(not_found_best_share=0.5, look_alike_share=1.0)
    n = len(space.tags)
    likelihood = photo_likelihood(space, "not_found", None, 0.4, config=config, best="f1/hall")
    half = (0.4 * (n - 1) / 0.6) ** 0.5
    assert likelihood[space.state("f1/hall")] == pytest.approx(half)
    assert likelihood[space.state("f2/hall")] == pytest.approx(half)
    assert likelihood[space.state("lobby")] == 1.0 and likelihood[space.unmapped] == config.not_found_ratio
    # Off (0), or no candidate known to the map: the unmapped state alone gains.
    for off, best in ((JourneyConfig(not_found_best_share=0.0), "f1/hall"), (config, "not-a-place")):
        flat = photo_likelihood(space, "not_found", None, 0.4, config=off, best=best)
        assert np.all(flat[: space.unmapped] == 1.0)


def test_the_places_a_photos_vote_kept_or_rejected_gain_unless_the_photo_localized():
    space = _twin_floors()
    config = JourneyConfig(vote_kept_ratio=3.0, vote_rejected_ratio=1.5, look_alike_share=0.5)
    n = len(space.tags)
    ratio = 0.3 * (n - 1) / 0.7
    kept, rejected = ["f1/room", "lobby", "gone"], ["f2/room", "f1/hall"]
    unsure = photo_likelihood(space, "uncertain", "f1/hall", 0.3, config=config, kept=kept, rejected=rejected)
    # The named place and its look-alike keep their ratios when larger; a kept tag wins over rejected.
    assert unsure[space.state("f1/hall")] == pytest.approx(ratio)
    assert unsure[space.state("f2/hall")] == pytest.approx(max(ratio**0.5, 1.0))
    assert unsure[space.state("f1/room")] == 3.0 and unsure[space.state("lobby")] == 3.0
    assert unsure[space.state("f2/room")] == 1.5 and unsure[space.unmapped] == 1.0
    # A photo found nowhere: the vote counts beside the unmapped state's gain.
    nowhere = photo_likelihood(space, "not_found", None, 0.0, config=config, kept=kept, rejected=rejected)
    assert nowhere[space.state("f1/room")] == 3.0 and nowhere[space.state("f2/room")] == 1.5
    assert nowhere[space.state("f2/hall")] == 1.0 and nowhere[space.unmapped] == config.not_found_ratio
    # A localized answer's vote is already in its confidence.
    sure = photo_likelihood(space, "localized", "f1/hall", 0.3, config=config, kept=kept, rejected=rejected)
    assert sure[space.state("f1/room")] == 1.0 and sure[space.state("f2/room")] == 1.0


@pytest.mark.parametrize("decay", [0.0, 1.0, 2.0])
def test_photos_of_one_standstill_count_as_one_photo_to_the_sum_of_their_weights(decay):
    space = _twin_floors()
    config = JourneyConfig(photo_power=1.0, uncertain_ratio=1e9, standstill_decay=decay)
    assert [standstill_weight(k, config) for k in (1, 2, 3)] == pytest.approx([1.0, 2.0**-decay, 3.0**-decay])
    belief = uniform(space, config)
    for k in (1, 2, 3):
        belief = observe(
            belief,
            photo_likelihood(space, "uncertain", "f1/room", 0.4, config=config, weight=standstill_weight(k, config)),
        )
    total = sum(standstill_weight(k, config) for k in (1, 2, 3))
    once = photo_likelihood(space, "uncertain", "f1/room", 0.4, config=config)
    expected = uniform(space, config) * once**total
    np.testing.assert_allclose(belief, expected / expected.sum(), atol=1e-12)
