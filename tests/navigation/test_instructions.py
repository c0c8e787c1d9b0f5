"""Spoken instructions: exact sentences, elevator and stairs merging, turns, arrival."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from app.navigation.graph import BuildingGraph, Place
from app.navigation.instructions import spoken_instructions, turn_phrase
from app.navigation.routing import shortest_route

DATASETS = Path(__file__).resolve().parents[2].parent / "shared" / "datasets"


def say(g: BuildingGraph, source: str, target: str) -> list[str]:
    return spoken_instructions(g, shortest_route(g, source, target))


def _ie_tower() -> BuildingGraph:
    path = DATASETS / "ie-tower-dev" / "graph.json"
    if not path.exists():
        pytest.skip(f"{path} is not present")
    spec = json.loads(path.read_text())
    return BuildingGraph.from_spec(spec["nodes"], spec["edges"])


def test_ie_tower_up_by_elevator() -> None:
    assert say(_ie_tower(), "floor8/hallway", "floor10/classroom") == [
        "Walk about 9 steps to Floor 8 elevator.",
        "Take the elevator up 2 floors to Floor 10 elevator.",
        "Walk about 36 steps to Floor 10 hallway.",
        "Walk about 15 steps to Floor 10 classroom.",
        "You have arrived at Floor 10 classroom.",
    ]


def test_ie_tower_down_from_the_top() -> None:
    assert say(_ie_tower(), "floor11/hallway", "basement3/food_corner") == [
        "Walk about 24 steps to Floor 11 elevator.",
        "Take the elevator down 14 floors to Basement 3 floor information.",
        "Walk about 9 steps to Basement 3 food corner.",
        "You have arrived at Basement 3 food corner.",
    ]


def test_ie_tower_already_there() -> None:
    assert say(_ie_tower(), "floor4/central", "floor4/central") == ["You are already at Floor 4 central."]


# -- a hand-made tower: stairs only between 2 and 3, elevator between every floor ---------

TOWER_NODES: list[dict[str, Any]] = [
    {"tag": "f1/lift", "name": "Floor 1 lift", "floor": 1},
    {"tag": "f2/lift", "name": "Floor 2 lift", "floor": 2},
    {"tag": "f3/lift", "name": "Floor 3 lift", "floor": 3},
    {"tag": "f3/hall", "name": "Floor 3 hall", "floor": 3},
    {"tag": "f2/stairs", "name": "Floor 2 stairs", "floor": 2},
    {"tag": "f3/stairs", "name": "Floor 3 stairs", "floor": 3},
    {"tag": "f4/stairs", "name": "Floor 4 stairs", "floor": 4},
    {"tag": "roof", "name": "Roof"},
]
TOWER_EDGES: list[dict[str, Any]] = [
    {"from": "f1/lift", "to": "f2/lift", "steps": 4, "via": "elevator"},
    {"from": "f2/lift", "to": "f3/lift", "steps": 4, "via": "elevator"},
    {"from": "f3/lift", "to": "f3/hall", "steps": 1},
    {"from": "f3/hall", "to": "f3/stairs", "steps": 12},
    {"from": "f3/stairs", "to": "f2/stairs", "steps": 22, "via": "stairs"},
    {"from": "f3/stairs", "to": "f4/stairs", "steps": 20, "via": "stairs"},
    {"from": "f4/stairs", "to": "roof", "steps": 30, "via": "elevator"},
]
TOWER = BuildingGraph.from_spec(TOWER_NODES, TOWER_EDGES)


def test_elevator_legs_merge_into_one_sentence() -> None:
    assert say(TOWER, "f1/lift", "f3/hall") == [
        "Take the elevator up 2 floors to Floor 3 lift.",
        "Walk about 1 step to Floor 3 hall.",
        "You have arrived at Floor 3 hall.",
    ]
    assert say(TOWER, "f3/lift", "f2/lift") == [
        "Take the elevator down 1 floor to Floor 2 lift.",
        "You have arrived at Floor 2 lift.",
    ]


def test_stairs_sentences_count_floors_and_steps() -> None:
    assert say(TOWER, "f3/hall", "f2/stairs") == [
        "Walk about 12 steps to Floor 3 stairs.",
        "Take the stairs down 1 floor to Floor 2 stairs, about 22 steps.",
        "You have arrived at Floor 2 stairs.",
    ]
    # two flights, no turn in between: one sentence with the summed steps
    assert say(TOWER, "f2/stairs", "f4/stairs") == [
        "Take the stairs up 2 floors to Floor 4 stairs, about 42 steps.",
        "You have arrived at Floor 4 stairs.",
    ]


def test_unknown_floor_falls_back_to_where() -> None:
    assert say(TOWER, "f4/stairs", "roof") == [
        "Take the elevator to Roof.",
        "You have arrived at Roof.",
    ]


def test_elevator_then_stairs_stay_separate() -> None:
    g = BuildingGraph.from_spec(
        TOWER_NODES,
        [
            {"from": "f2/lift", "to": "f3/lift", "steps": 4, "via": "elevator"},
            {"from": "f3/lift", "to": "f4/stairs", "steps": 20, "via": "stairs"},
        ],
    )
    assert say(g, "f2/lift", "f4/stairs") == [
        "Take the elevator up 1 floor to Floor 3 lift.",
        "Take the stairs up 1 floor to Floor 4 stairs, about 20 steps.",
        "You have arrived at Floor 4 stairs.",
    ]


# -- turns on a grid: x to the east, y to the north --------------------------------------
#
#   nw(0,10) --- n(5,10)
#                  |
#   w(0,5) ---- c(5,5) ---- e(10,5) --- far(15,6)
#                  |
#                s(5,0)

GRID_NODES: list[dict[str, Any]] = [
    {"tag": "c", "name": "Centre", "x": 5, "y": 5},
    {"tag": "n", "name": "North door", "x": 5, "y": 10},
    {"tag": "s", "name": "South door", "x": 5, "y": 0},
    {"tag": "e", "name": "East door", "x": 10, "y": 5},
    {"tag": "w", "name": "West door", "x": 0, "y": 5},
    {"tag": "nw", "name": "Cafeteria", "x": 0, "y": 10},
    {"tag": "far", "name": "Far end", "x": 15, "y": 6},
    {"tag": "dark", "name": "Dark room"},
]
GRID_EDGES: list[dict[str, Any]] = [
    {"from": "s", "to": "c", "steps": 10},
    {"from": "c", "to": "n", "steps": 10},
    {"from": "c", "to": "e", "steps": 9},
    {"from": "c", "to": "w", "steps": 11},
    {"from": "n", "to": "nw", "steps": 8},
    {"from": "e", "to": "far", "steps": 7},
    {"from": "far", "to": "dark", "steps": 3},
]
GRID = BuildingGraph.from_spec(GRID_NODES, GRID_EDGES)


def test_turn_left_and_right() -> None:
    assert say(GRID, "s", "w") == [
        "Walk about 10 steps to Centre.",
        "Turn left, then walk about 11 steps to West door.",
        "You have arrived at West door.",
    ]
    assert say(GRID, "s", "e") == [
        "Walk about 10 steps to Centre.",
        "Turn right, then walk about 9 steps to East door.",
        "You have arrived at East door.",
    ]


def test_straight_on_then_turns_at_each_junction() -> None:
    assert say(GRID, "s", "nw") == [
        "Walk about 10 steps to Centre.",
        "Continue straight on, then walk about 10 steps to North door.",
        "Turn left, then walk about 8 steps to Cafeteria.",
        "You have arrived at Cafeteria.",
    ]
    # a bend of about 11 degrees is still straight on
    assert say(GRID, "w", "far")[1:3] == [
        "Continue straight on, then walk about 9 steps to East door.",
        "Continue straight on, then walk about 7 steps to Far end.",
    ]


def test_no_turn_phrase_without_coordinates() -> None:
    assert say(GRID, "e", "dark") == [
        "Walk about 7 steps to Far end.",
        "Walk about 3 steps to Dark room.",
        "You have arrived at Dark room.",
    ]


def test_turn_phrase_thresholds() -> None:
    a, b = Place("a", "A", x=0, y=0), Place("b", "B", x=1, y=0)

    def heading(dx: float, dy: float) -> str | None:
        return turn_phrase(a, b, Place("c", "C", x=1 + dx, y=dy))

    assert heading(1, 0) == "Continue straight on"
    assert heading(1, 0.5) == "Continue straight on"  # 26.6 degrees left
    assert heading(1, 0.6) == "Turn left"  # 31.0 degrees
    assert heading(1, -0.6) == "Turn right"
    assert heading(0, 1) == "Turn left"
    assert heading(0, -1) == "Turn right"
    assert heading(-1, 0.5) == "Turn around"  # 153.4 degrees
    assert heading(-1, 0.6) == "Turn left"  # 149.0 degrees
    assert heading(-1, 0) == "Turn around"
    assert heading(0, 0) is None  # junction and next place coincide
    assert turn_phrase(a, b, Place("c", "C")) is None


@pytest.mark.parametrize(
    "before,junction,after",
    [
        # the differences overflow to inf: the angle was NaN, which fell through to "Turn right"
        ((-1e308, 0), (1e308, 0), (1e308, 1e308)),
        ((-1e308, -1e308), (1e308, 1e308), (-1e308, 1e308)),
        # finite differences whose products overflow: atan2(inf, inf) made up 45 degrees
        ((0, 0), (1e200, 0), (2e200, 1e200)),
    ],
)
def test_no_turn_phrase_when_the_arithmetic_overflows(
    before: tuple[float, float], junction: tuple[float, float], after: tuple[float, float]
) -> None:
    # Places built by hand: the graph validator refuses such coordinates.
    places = [Place(tag, tag.upper(), x=x, y=y) for tag, (x, y) in zip("abc", (before, junction, after))]
    assert turn_phrase(*places) is None


def test_no_turn_phrase_after_an_elevator() -> None:
    g = BuildingGraph.from_spec(
        [
            {"tag": "l1", "name": "Lift 1", "floor": 1, "x": 0, "y": 0},
            {"tag": "l2", "name": "Lift 2", "floor": 2, "x": 0, "y": 0},
            {"tag": "h2", "name": "Hall 2", "floor": 2, "x": 0, "y": 5},
            {"tag": "r2", "name": "Room 2", "floor": 2, "x": 5, "y": 5},
        ],
        [
            {"from": "l1", "to": "l2", "steps": 4, "via": "elevator"},
            {"from": "l2", "to": "h2", "steps": 5},
            {"from": "h2", "to": "r2", "steps": 5},
        ],
    )
    assert say(g, "l1", "r2") == [
        "Take the elevator up 1 floor to Lift 2.",
        "Walk about 5 steps to Hall 2.",
        "Turn right, then walk about 5 steps to Room 2.",
        "You have arrived at Room 2.",
    ]


def test_a_lift_ride_that_turns_back_is_two_sentences() -> None:
    # Up to a sky lobby in one lift, then down two floors in another: as one group it was
    # spoken as the net change, "up 28 floors".
    g = BuildingGraph.from_spec(
        [
            {"tag": "g", "name": "Ground lift", "floor": 0},
            {"tag": "sky", "name": "Sky lobby", "floor": 30},
            {"tag": "f28", "name": "Floor 28 lift", "floor": 28},
            {"tag": "f32", "name": "Floor 32 lift", "floor": 32},
        ],
        [
            {"from": "g", "to": "sky", "steps": 30, "via": "elevator"},
            {"from": "sky", "to": "f28", "steps": 10, "via": "elevator"},
            {"from": "sky", "to": "f32", "steps": 10, "via": "elevator"},
        ],
    )
    assert say(g, "g", "f28") == [
        "Take the elevator up 30 floors to Sky lobby.",
        "Take the elevator down 2 floors to Floor 28 lift.",
        "You have arrived at Floor 28 lift.",
    ]
    assert say(g, "g", "f32") == [  # the same way all along: still one sentence
        "Take the elevator up 32 floors to Floor 32 lift.",
        "You have arrived at Floor 32 lift.",
    ]


def test_stairs_up_then_down_are_two_sentences() -> None:
    g = BuildingGraph.from_spec(
        [
            {"tag": "s0", "name": "West stairs", "floor": 0},
            {"tag": "s1", "name": "Bridge", "floor": 1},
            {"tag": "s0e", "name": "East stairs", "floor": 0},
        ],
        [
            {"from": "s0", "to": "s1", "steps": 20, "via": "stairs"},
            {"from": "s1", "to": "s0e", "steps": 20, "via": "stairs"},
        ],
    )
    assert say(g, "s0", "s0e") == [
        "Take the stairs up 1 floor to Bridge, about 20 steps.",
        "Take the stairs down 1 floor to East stairs, about 20 steps.",
        "You have arrived at East stairs.",
    ]


def test_a_name_that_ends_a_sentence_itself_gets_no_second_stop() -> None:
    g = BuildingGraph.from_spec(
        [{"tag": "a", "name": "Lobby"}, {"tag": "b", "name": "Help desk?"}, {"tag": "c", "name": "Main St."}],
        [{"from": "a", "to": "b", "steps": 3}, {"from": "b", "to": "c", "steps": 4}],
    )
    assert say(g, "a", "c") == [
        "Walk about 3 steps to Help desk?",
        "Walk about 4 steps to Main St.",
        "You have arrived at Main St.",
    ]
    assert say(g, "c", "c") == ["You are already at Main St."]


def test_no_turn_phrase_when_the_place_before_the_junction_coincides_with_it() -> None:
    """A lift door and its lobby mapped at one spot: there is no incoming heading, and
    atan2(0, 0) = 0 would have said "Continue straight on" whatever the way out."""
    door, lobby = Place("d", "Door", x=2, y=2), Place("l", "Lobby", x=2, y=2)
    for after in (Place("w", "West", x=-3, y=2), Place("n", "North", x=2, y=9)):
        assert turn_phrase(door, lobby, after) is None


def test_no_turn_phrase_after_the_stairs_even_with_coordinates() -> None:
    """Off the stairs the user faces whichever way the flight turned: a "Turn left" computed
    from the stairwell's two ends would be a guess. Here the places are apart, so the turn
    is computable and only the rule keeps it unsaid."""
    g = BuildingGraph.from_spec(
        [
            {"tag": "s1", "name": "Stairs 1", "floor": 1, "x": 0, "y": 0},
            {"tag": "s2", "name": "Stairs 2", "floor": 2, "x": 0, "y": 3},
            {"tag": "h2", "name": "Hall 2", "floor": 2, "x": -5, "y": 3},
            {"tag": "r2", "name": "Room 2", "floor": 2, "x": -5, "y": 9},
        ],
        [
            {"from": "s1", "to": "s2", "steps": 18, "via": "stairs"},
            {"from": "s2", "to": "h2", "steps": 6},
            {"from": "h2", "to": "r2", "steps": 7},
        ],
    )
    assert turn_phrase(g.place("s1"), g.place("s2"), g.place("h2")) == "Turn left"  # computable
    assert say(g, "s1", "r2") == [
        "Take the stairs up 1 floor to Stairs 2, about 18 steps.",
        "Walk about 6 steps to Hall 2.",
        "Turn right, then walk about 7 steps to Room 2.",
        "You have arrived at Room 2.",
    ]


def test_a_level_lift_leg_neither_splits_nor_turns_the_ride() -> None:
    """Up 30 floors, across the sky lobby in a level (or unknown-floor) lift leg, then down
    2: the level leg joins the ride up, and the ride down stays a sentence of its own.
    Forgetting the heading at the level leg would merge it all into "up 28 floors"."""
    g = BuildingGraph.from_spec(
        [
            {"tag": "g", "name": "Ground lift", "floor": 0},
            {"tag": "sky", "name": "Sky lobby", "floor": 30},
            {"tag": "sky2", "name": "Sky lobby east", "floor": 30},
            {"tag": "f28", "name": "Floor 28 lift", "floor": 28},
            {"tag": "mid", "name": "Transfer lift"},
            {"tag": "f3", "name": "Floor 3 lift", "floor": 3},
        ],
        [
            {"from": "g", "to": "sky", "steps": 30, "via": "elevator"},
            {"from": "sky", "to": "sky2", "steps": 5, "via": "elevator"},
            {"from": "sky2", "to": "f28", "steps": 10, "via": "elevator"},
            {"from": "g", "to": "mid", "steps": 4, "via": "elevator"},
            {"from": "mid", "to": "f3", "steps": 4, "via": "elevator"},
        ],
    )
    assert say(g, "g", "f28") == [
        "Take the elevator up 30 floors to Sky lobby east.",
        "Take the elevator down 2 floors to Floor 28 lift.",
        "You have arrived at Floor 28 lift.",
    ]
    # an unknown floor in between: one ride, counted from the two known ends
    assert say(g, "g", "f3") == [
        "Take the elevator up 3 floors to Floor 3 lift.",
        "You have arrived at Floor 3 lift.",
    ]


def test_stairs_that_stay_on_one_floor_name_no_floor_change() -> None:
    """A few steps between two split levels mapped on one floor: "down 0 floors" is
    nonsense to hear; the sentence just says where to."""
    g = BuildingGraph.from_spec(
        [{"tag": "a", "name": "Gallery", "floor": 2}, {"tag": "b", "name": "Mezzanine", "floor": 2}],
        [{"from": "a", "to": "b", "steps": 6, "via": "stairs"}],
    )
    assert say(g, "a", "b") == [
        "Take the stairs to Mezzanine, about 6 steps.",
        "You have arrived at Mezzanine.",
    ]
