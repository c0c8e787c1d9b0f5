"""Dijkstra against brute force, tie-breaking, unreachable places, destination names."""

from __future__ import annotations

import difflib
import heapq
import json
import random
import tracemalloc
import unicodedata
from pathlib import Path
from typing import Any

import pytest

from app.errors import InvalidInput, NotFound, UnknownDestination, UnknownPlace
from app.navigation.graph import BuildingGraph
from app.navigation.routing import Leg, Route, edit_distance, resolve_place, resolve_tag, shortest_route

DATASETS = Path(__file__).resolve().parents[2].parent / "shared" / "datasets"


def random_spec(seed: int, n_nodes: int = 8, n_edges: int = 14) -> tuple[list, list]:
    """A seeded random graph: small steps (many ties), some one-way and parallel edges."""
    rng = random.Random(seed)
    nodes = [{"tag": f"n{i}", "name": f"Node {i}"} for i in range(n_nodes)]
    edges = []
    for _ in range(n_edges):
        a, b = rng.sample(range(n_nodes), 2)
        edges.append(
            {
                "from": f"n{a}",
                "to": f"n{b}",
                "steps": rng.randint(1, 4),
                "bidirectional": rng.random() < 0.6,
            }
        )
    return nodes, edges


def brute_force(nodes: list, edges: list, source: str, target: str) -> tuple[int, tuple[str, ...]] | None:
    """The best simple path by (steps, legs, tags), enumerating every simple path."""
    weight: dict[tuple[str, str], int] = {}
    for e in edges:
        pairs = [(e["from"], e["to"])]
        if e.get("bidirectional", True):
            pairs.append((e["to"], e["from"]))
        for pair in pairs:
            weight[pair] = min(weight.get(pair, e["steps"]), e["steps"])
    best: tuple[int, int, tuple[str, ...]] | None = None

    def walk(path: tuple[str, ...], steps: int) -> None:
        nonlocal best
        if path[-1] == target:
            key = (steps, len(path) - 1, path)
            if best is None or key < best:
                best = key
            return
        for (a, b), w in weight.items():
            if a == path[-1] and b not in path:
                walk((*path, b), steps + w)

    walk((source,), 0)
    return None if best is None else (best[0], best[2])


@pytest.mark.parametrize("seed", range(12))
def test_dijkstra_matches_brute_force(seed: int) -> None:
    nodes, edges = random_spec(seed, n_edges=8 + seed)
    g = BuildingGraph.from_spec(nodes, edges)
    reached = 0
    for source in g.tags:
        for target in g.tags:
            if source == target:
                continue
            truth = brute_force(nodes, edges, source, target)
            if truth is None:
                with pytest.raises(InvalidInput, match="not connected"):
                    shortest_route(g, source, target)
                continue
            reached += 1
            route = shortest_route(g, source, target)
            assert (route.total_steps, route.tags) == truth
            assert route.total_steps == sum(leg.steps for leg in route.legs)
            for leg in route.legs:
                assert g.link(leg.source, leg.target) is not None
    assert reached > 0


def reference_route(g: BuildingGraph, source: str, target: str) -> tuple[int, tuple[str, ...]] | None:
    """The former Dijkstra, which kept each route's whole path (quadratic on a corridor):
    (steps, legs, path) is a total order that extending a route preserves, so it returns
    the brute force's answer; it stands in for it where enumerating paths is too slow."""
    heap = [(0, 0, (source,))]
    done: set[str] = set()
    while heap:
        steps, n_legs, path = heapq.heappop(heap)
        if path[-1] in done:
            continue
        done.add(path[-1])
        if path[-1] == target:
            return steps, path
        for link in g.links(path[-1]):
            if link.target not in done:
                heapq.heappush(heap, (steps + link.steps, n_legs + 1, (*path, link.target)))
    return None


def grid_spec(side: int) -> tuple[list, list]:
    """A side x side grid of one-step corridors: a great many routes of equal steps."""
    nodes = [{"tag": f"r{r}c{c}", "name": f"R{r}C{c}"} for r in range(side) for c in range(side)]
    edges = [
        {"from": f"r{r}c{c}", "to": f"r{r + dr}c{c + dc}", "steps": 1}
        for r in range(side)
        for c in range(side)
        for dr, dc in ((0, 1), (1, 0))
        if r + dr < side and c + dc < side
    ]
    return nodes, edges


@pytest.mark.parametrize(
    "spec",
    [grid_spec(6), *(random_spec(seed, 30, 60) for seed in range(4))],
    ids=["grid", "random0", "random1", "random2", "random3"],
)
def test_dijkstra_matches_the_path_keeping_dijkstra(spec: tuple[list, list]) -> None:
    g = BuildingGraph.from_spec(*spec)
    for source in g.tags:
        for target in g.tags:
            if source == target:
                continue
            truth = reference_route(g, source, target)
            if truth is None:
                with pytest.raises(InvalidInput):
                    shortest_route(g, source, target)
            else:
                route = shortest_route(g, source, target)
                assert (route.total_steps, route.tags) == truth


def test_a_long_corridor_costs_memory_in_proportion_to_its_length() -> None:
    """Keeping each place's whole path made a 3,000-place corridor hold ~4.5 million
    references (tens of MB); predecessor links keep it to a few per place."""
    n = 3000
    g = BuildingGraph.from_spec(
        [{"tag": f"n{i}", "name": f"N{i}"} for i in range(n)],
        [{"from": f"n{i}", "to": f"n{i + 1}", "steps": 1} for i in range(n - 1)],
    )
    tracemalloc.start()
    try:
        route = shortest_route(g, "n0", f"n{n - 1}")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert route.total_steps == n - 1 and route.tags == tuple(f"n{i}" for i in range(n))
    assert peak < 5_000_000


def test_route_does_not_depend_on_spec_order() -> None:
    nodes, edges = random_spec(99, n_edges=16)
    g1 = BuildingGraph.from_spec(nodes, edges)
    g2 = BuildingGraph.from_spec(nodes[::-1], edges[::-1])
    for source in g1.tags:
        for target in g1.tags:
            try:
                r1 = shortest_route(g1, source, target)
            except InvalidInput:
                with pytest.raises(InvalidInput):
                    shortest_route(g2, source, target)
                continue
            assert shortest_route(g2, source, target) == r1


def _graph(edges: list[dict[str, Any]], tags: str = "abcde") -> BuildingGraph:
    return BuildingGraph.from_spec([{"tag": t, "name": t.upper()} for t in tags], edges)


def test_ties_prefer_fewer_legs_then_smaller_tags() -> None:
    g = _graph(
        [
            {"from": "a", "to": "c", "steps": 2},
            {"from": "c", "to": "d", "steps": 2},
            {"from": "a", "to": "b", "steps": 2},
            {"from": "b", "to": "d", "steps": 2},
            {"from": "a", "to": "e", "steps": 1},
            {"from": "e", "to": "b", "steps": 1},
        ]
    )
    # a-b-d, a-c-d and a-e-b-d all take 4 steps: fewest legs, then 'b' < 'c'.
    assert shortest_route(g, "a", "d").tags == ("a", "b", "d")
    g = _graph(
        [
            {"from": "a", "to": "b", "steps": 2},
            {"from": "b", "to": "c", "steps": 2},
            {"from": "a", "to": "c", "steps": 4},
        ]
    )
    assert shortest_route(g, "a", "c").legs == (Leg("a", "c", 4, "walk"),)


def test_one_way_edges_are_honoured() -> None:
    g = _graph(
        [
            {"from": "a", "to": "b", "steps": 1, "bidirectional": False},
            {"from": "b", "to": "c", "steps": 1, "bidirectional": False},
            {"from": "a", "to": "c", "steps": 10, "via": "stairs"},
        ]
    )
    assert shortest_route(g, "a", "c") == Route("a", "c", 2, (Leg("a", "b", 1, "walk"), Leg("b", "c", 1, "walk")))
    assert shortest_route(g, "c", "a") == Route("c", "a", 10, (Leg("c", "a", 10, "stairs"),))
    one_way = _graph([{"from": "a", "to": "b", "steps": 1, "bidirectional": False}])
    assert shortest_route(one_way, "a", "b").total_steps == 1
    with pytest.raises(InvalidInput) as caught:
        shortest_route(one_way, "b", "a")
    assert caught.value.detail == "no route from B ('b') to A ('a'): the two places are not connected"


def test_same_place_is_a_zero_length_route() -> None:
    g = _graph([{"from": "a", "to": "b", "steps": 3}])
    assert shortest_route(g, "a", "a") == Route("a", "a", 0, ())
    assert shortest_route(g, "e", "e").tags == ("e",)  # even when isolated


def test_unreachable_is_invalid_input_with_both_ends() -> None:
    g = _graph([{"from": "a", "to": "b", "steps": 3}, {"from": "c", "to": "d", "steps": 3}])
    with pytest.raises(InvalidInput) as caught:
        shortest_route(g, "a", "d")
    assert type(caught.value) is InvalidInput
    assert caught.value.status_code == 422
    assert caught.value.to_body() == {
        "error": "invalid_input",
        "detail": "no route from A ('a') to D ('d'): the two places are not connected",
        "from": "a",
        "to": "d",
    }


def test_unknown_tag_is_not_found() -> None:
    g = _graph([{"from": "a", "to": "b", "steps": 3}])
    with pytest.raises(NotFound, match="unknown tag 'zz'"):
        shortest_route(g, "a", "zz")
    with pytest.raises(NotFound, match="unknown tag 'zz'"):
        shortest_route(g, "zz", "a")


# -- destinations ------------------------------------------------------------------------

PLACES = BuildingGraph.from_spec(
    [
        {"tag": "floor1/hallway", "name": "Floor 1 hallway"},
        {"tag": "floor1/elevator", "name": "Floor 1 elevator"},
        {"tag": "floor1/cafe", "name": "Cafeteria"},
        {"tag": "floor10/hallway", "name": "Floor 10 hallway"},
        {"tag": "floor2/post_office", "name": "Post office"},
        {"tag": "Lab", "name": "Robotics lab"},
        {"tag": "lab", "name": "Lab annex"},
    ],
    [],
)


@pytest.mark.parametrize(
    ("query", "tag"),
    [
        ("floor1/cafe", "floor1/cafe"),  # exact tag
        ("FLOOR1/CAFE", "floor1/cafe"),  # tag, any case
        ("cafeteria", "floor1/cafe"),  # name, any case
        ("  floor 1   HALLWAY ", "floor1/hallway"),  # spaces normalised
        ("Floor 1 hallway", "floor1/hallway"),  # exact name beats prefix of "Floor 10 hallway"
        ("floor1/elev", "floor1/elevator"),  # tag prefix
        ("Caf", "floor1/cafe"),  # name prefix
        ("post off", "floor2/post_office"),  # word prefixes
        ("10 hall", "floor10/hallway"),
        ("office", "floor2/post_office"),  # a whole later word
        ("Lab", "Lab"),  # exact tag with its case wins
        ("lab", "lab"),
        ("robotics", "Lab"),
        ("cafetria", "floor1/cafe"),  # a word one edit away
        ("elevatr", "floor1/elevator"),
        ("post ofice", "floor2/post_office"),  # a misspelt word after a right one
        ("Cafétéria", "floor1/cafe"),  # accents ignored
    ],
)
def test_resolve_place(query: str, tag: str) -> None:
    assert resolve_place(PLACES, query) == tag


def test_ambiguous_destination_lists_candidates() -> None:
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(PLACES, "floor1")
    assert caught.value.status_code == 422
    assert caught.value.to_body() == {
        "error": "unknown_destination",
        "detail": "'floor1' matches 4 places",
        "candidates": [
            {"tag": "floor1/cafe", "name": "Cafeteria"},
            {"tag": "floor1/elevator", "name": "Floor 1 elevator"},
            {"tag": "floor1/hallway", "name": "Floor 1 hallway"},
            {"tag": "floor10/hallway", "name": "Floor 10 hallway"},
        ],
    }


def test_ambiguous_at_the_exact_stage() -> None:
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(PLACES, "LAB")
    assert caught.value.detail == "'LAB' matches 2 places"
    assert [c["tag"] for c in caught.value.extra["candidates"]] == ["Lab", "lab"]


def test_unknown_destination_suggests_close_names() -> None:
    """Past max_typos a name is only suggested, never taken."""
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(PLACES, "caffeeteeria")  # three edits from "cafeteria"
    assert caught.value.detail == "no place matches 'caffeeteeria'"
    assert caught.value.extra["candidates"] == [{"tag": "floor1/cafe", "name": "Cafeteria"}]
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(PLACES, "eelevvaattor")
    assert caught.value.extra["candidates"] == [{"tag": "floor1/elevator", "name": "Floor 1 elevator"}]
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(PLACES, "zzzz")
    assert caught.value.extra["candidates"] == []


NFD = unicodedata.normalize("NFD", "Café")  # "Cafe" and a combining acute accent
UNICODE_PLACES = BuildingGraph.from_spec(
    [
        {"tag": "f1/" + NFD.lower(), "name": NFD + " du coin"},
        {"tag": "f1/strasse", "name": "Straße"},
        {"tag": "f1/lobby", "name": "Lobby"},
        {"tag": "f2/ｌｉｆｔ", "name": "Lift"},  # a fullwidth tag
    ],
    [],
)


@pytest.mark.parametrize(
    ("query", "tag"),
    [
        ("Café du coin", "f1/" + NFD.lower()),  # composed query, decomposed name
        ("café", "f1/" + NFD.lower()),  # a prefix, across the forms
        ("f1/café", "f1/" + NFD.lower()),  # the tag, composed
        ("ＬＯＢＢＹ", "f1/lobby"),  # fullwidth letters
        ("STRASSE", "f1/strasse"),
        ("f2/lift", "f2/ｌｉｆｔ"),  # the exact tag in its NFKC form
    ],
)
def test_resolve_place_across_unicode_forms(query: str, tag: str) -> None:
    assert resolve_place(UNICODE_PLACES, query) == tag


def test_candidates_sort_tags_with_digits_int_refuses() -> None:
    """'²' is a digit to str.isdigit but not to int(): sorting such a tag raised ValueError."""
    g = BuildingGraph.from_spec([{"tag": "room1²", "name": "Room one"}, {"tag": "room0", "name": "Room two"}], [])
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(g, "room")
    assert [c["tag"] for c in caught.value.extra["candidates"]] == ["room0", "room1²"]


def test_unknown_destination_compares_in_full_only_what_can_be_suggested(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """SequenceMatcher.ratio() on every text of every place took 2.4 s for 2,000 places;
    its cheap upper bounds rule out what cannot reach SUGGESTION_CUTOFF."""
    calls = 0
    ratio = difflib.SequenceMatcher.ratio

    def counted(self: difflib.SequenceMatcher) -> float:
        nonlocal calls
        calls += 1
        return ratio(self)

    monkeypatch.setattr(difflib.SequenceMatcher, "ratio", counted)
    g = BuildingGraph.from_spec(
        [{"tag": f"floor{i % 40}/room_{i}", "name": f"Floor {i % 40} room {i} north wing"} for i in range(500)], []
    )
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(g, "x" * 200)
    assert caught.value.extra["candidates"] == [] and calls == 0
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(g, "room 12 north wingspan")  # four edits from "wing": suggested only
    assert caught.value.extra["candidates"][0] == {"tag": "floor12/room_12", "name": "Floor 12 room 12 north wing"}


def test_empty_destination() -> None:
    with pytest.raises(UnknownDestination, match="empty"):
        resolve_place(PLACES, "   ")


def _ie_tower() -> BuildingGraph:
    path = DATASETS / "ie-tower-dev" / "graph.json"
    if not path.exists():
        pytest.skip(f"{path} is not present")
    spec = json.loads(path.read_text())
    return BuildingGraph.from_spec(spec["nodes"], spec["edges"])


def test_ie_tower_destinations() -> None:
    g = _ie_tower()
    assert resolve_place(g, "Floor 10 classroom") == "floor10/classroom"
    assert resolve_place(g, "post off") == "basement4/post_office"
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(g, "hallway")
    assert caught.value.detail == "'hallway' matches 11 places"
    assert len(caught.value.extra["candidates"]) == 10
    assert caught.value.extra["candidates"][:2] == [
        {"tag": "basement2/hallway_walkpath", "name": "Basement 2 hallway walkpath"},
        {"tag": "basement4/hallway_bathroom", "name": "Basement 4 hallway bathroom"},
    ]
    assert resolve_place(g, "cafeteria") == "basement4/cateferia_belowview"  # the dataset spells it "cateferia"


def test_ie_tower_route_by_elevator() -> None:
    g = _ie_tower()
    route = shortest_route(g, "floor8/hallway", "floor10/classroom")
    assert route.total_steps == 68
    assert route.tags == (
        "floor8/hallway",
        "floor8/elevator",
        "floor9/hallway",
        "floor10/elevator",
        "floor10/hallway",
        "floor10/classroom",
    )
    assert [leg.via for leg in route.legs] == ["walk", "elevator", "elevator", "walk", "walk"]


def test_resolve_tag_takes_the_tag_in_another_unicode_form() -> None:
    from app.navigation.routing import resolve_tag

    g = BuildingGraph.from_spec([{"tag": "floor1/caf\u00e9", "name": "Caf\u00e9"}, {"tag": "b", "name": "B"}], [])
    assert resolve_tag(g, "floor1/caf\u00e9") == "floor1/caf\u00e9"
    assert resolve_tag(g, "floor1/cafe\u0301") == "floor1/caf\u00e9"  # decomposed, as macOS types it
    assert resolve_tag(g, "\uff42") == "b"  # fullwidth
    assert resolve_tag(g, "c") is None


def test_a_tag_stored_in_two_unicode_forms_is_asked_about_not_guessed() -> None:
    """Two tags that differ only in Unicode form are two places to a graph stored before
    uploads refused them (the readers' validator still takes it).
    A query in a third form must list both rather than take whichever the spec put first:
    a wrong start or destination is a wrong route, spoken with confidence."""
    composed = "f1/caf\u00e9"
    decomposed = unicodedata.normalize("NFD", composed)
    g = BuildingGraph.from_spec([{"tag": composed, "name": "Cafe east"}, {"tag": decomposed, "name": "Cafe west"}], [])
    fullwidth = "\uff461/caf\u00e9"  # "ｆ1/café": NFKC-equal to both
    assert resolve_tag(g, fullwidth) is None
    assert resolve_tag(g, composed) == composed and resolve_tag(g, decomposed) == decomposed
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(g, fullwidth)
    assert caught.value.detail == f"{fullwidth!r} matches 2 places"
    assert {c["tag"] for c in caught.value.extra["candidates"]} == {composed, decomposed}


@pytest.mark.parametrize("query", ["?!", "--", "\u2192"])
def test_a_query_without_letters_or_digits_matches_no_place(query: str) -> None:
    """No words in the query: the word-prefix rule must not match every place (an empty
    run of words is a prefix of anything), which would answer "'?!' matches 7 places"."""
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(PLACES, query)
    assert caught.value.detail == f"no place matches {query!r}"
    assert caught.value.extra["candidates"] == []


def test_candidates_read_floor_numbers_as_numbers() -> None:
    """Candidates are listed floor 2 before floor 10, as a person reads them, not as
    strings ("floor10" < "floor2")."""
    g = BuildingGraph.from_spec(
        [{"tag": t, "name": f"Cafe {t[:-5]}"} for t in ("floor10/cafe", "floor2/cafe", "floor1/cafe")], []
    )
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(g, "cafe")
    assert [c["tag"] for c in caught.value.extra["candidates"]] == ["floor1/cafe", "floor2/cafe", "floor10/cafe"]


def test_at_most_five_suggestions_best_then_in_tag_order() -> None:
    """ "hallow" is as alike (0.8: "hall" of 4 + 6 letters) to the word "hall" of each of eight
    places, and two edits from it (one more than a 4-letter word takes): the answer lists
    MAX_SUGGESTIONS of them, the first in natural tag order."""
    g = BuildingGraph.from_spec([{"tag": f"hall{i}", "name": f"Hall {i}"} for i in (12, 3, 10, 1, 2, 11, 4, 5)], [])
    assert difflib.SequenceMatcher(None, "hall", "hallow").ratio() == 0.8
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(g, "hallow")
    assert caught.value.detail == "no place matches 'hallow'"
    assert caught.value.extra["candidates"] == [{"tag": f"hall{i}", "name": f"Hall {i}"} for i in range(1, 6)]


# -- misspelt places ---------------------------------------------------------------------

# The real dataset's spelling: ie-tower-dev names its cafeteria "cateferia" (two letters swapped
# across one), so the README's destination=cafeteria must find it.
MISSPELT = BuildingGraph.from_spec(
    [
        {"tag": "basement4/cateferia_belowview", "name": "Basement 4 cateferia belowview"},
        {"tag": "basement4/post_office", "name": "Basement 4 post office"},
        {"tag": "basement3/food_corner", "name": "Basement 3 food corner"},
        {"tag": "floor2/hallway", "name": "Floor 2 hallway"},
        {"tag": "floor3/lab", "name": "Floor 3 lab"},
    ],
    [],
)


@pytest.mark.parametrize("query", ["cafeteria", "CAFETERIA", "Cafetería", "cafeteria belowview", "cateferia"])
def test_a_misspelt_place_is_found_by_the_right_spelling(query: str) -> None:
    assert resolve_place(MISSPELT, query) == "basement4/cateferia_belowview"


def test_an_exact_word_beats_a_misspelt_one() -> None:
    g = BuildingGraph.from_spec(
        [{"tag": "b4/cateferia", "name": "Basement 4 cateferia"}, {"tag": "f2/cafeteria", "name": "Floor 2 cafeteria"}],
        [],
    )
    assert resolve_place(g, "cafeteria") == "f2/cafeteria"
    assert resolve_place(g, "cateferia") == "b4/cateferia"


def test_a_misspelling_close_to_several_places_lists_them() -> None:
    g = BuildingGraph.from_spec(
        [{"tag": "b4/cateferia", "name": "Basement 4 cateferia"}, {"tag": "f2/cafeteria", "name": "Floor 2 cafeteria"}],
        [],
    )
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(g, "cafeferia")  # one edit from each
    assert caught.value.status_code == 422
    assert caught.value.to_body() == {
        "error": "unknown_destination",
        "detail": "'cafeferia' matches 2 places",
        "candidates": [
            {"tag": "b4/cateferia", "name": "Basement 4 cateferia"},
            {"tag": "f2/cafeteria", "name": "Floor 2 cafeteria"},
        ],
    }


@pytest.mark.parametrize(
    "query",
    [
        "floor 3 hallway",  # numbers are never misspelt: floor 3 is not floor 2
        "lob",  # under 4 letters a word must be right
        "zzzz",
    ],
)
def test_what_is_not_close_enough_matches_no_place(query: str) -> None:
    with pytest.raises(UnknownDestination) as caught:
        resolve_place(MISSPELT, query)
    assert caught.value.detail == f"no place matches {query!r}"


def test_a_route_start_is_resolved_alike_and_says_it_is_the_start() -> None:
    assert resolve_place(MISSPELT, "cafeteria", role="start") == "basement4/cateferia_belowview"
    with pytest.raises(UnknownPlace) as caught:
        resolve_place(MISSPELT, "basement4", role="start")
    assert not isinstance(caught.value, UnknownDestination)
    assert caught.value.to_body()["error"] == "unknown_place"
    assert caught.value.detail == "start: 'basement4' matches 2 places"
    with pytest.raises(UnknownPlace, match="start: no place matches 'attic'"):
        resolve_place(MISSPELT, "attic", role="start")


@pytest.mark.parametrize(
    ("a", "b", "distance"),
    [
        ("cafeteria", "cateferia", 2),
        ("ofice", "office", 1),
        ("hallwya", "hallway", 1),  # neighbours swapped: one edit
        ("abc", "abc", 0),
        ("kitten", "sitting", 3),
    ],
)
def test_edit_distance(a: str, b: str, distance: int) -> None:
    assert edit_distance(a, b, 5) == distance
    assert edit_distance(a, b, distance) == distance
    if distance:
        assert edit_distance(a, b, distance - 1) == distance  # past the bound: bound + 1


def test_misspelt_words_are_looked_up_fast_on_a_large_building() -> None:
    """Rule 5 compares the query's words with the building's distinct words, not every place's."""
    import time

    g = BuildingGraph.from_spec(
        [
            {"tag": f"floor{i % 40}/room_{i}", "name": f"Floor {i % 40} room {i} {w} wing"}
            for i, w in enumerate(["north", "south", "east", "west"] * 500)
        ],
        [],
    )
    started = time.perf_counter()
    assert resolve_place(g, "floor 12 room 1012 nroth wing") == "floor12/room_1012"
    assert time.perf_counter() - started < 1.0
