"""BuildingGraph construction, adjacency and the spec validation messages."""

from __future__ import annotations

import copy
from typing import Any

import pytest

from app.errors import InvalidGraph, NotFound
from app.navigation.graph import MAX_COORDINATE, BuildingGraph, Link, Place, validate_graph_spec

NODES: list[dict[str, Any]] = [
    {"tag": "a", "name": "Alpha", "floor": 1, "x": 0, "y": 0},
    {"tag": "b", "name": "Bravo", "floor": 1},
    {"tag": "c", "name": "Charlie"},
    {"tag": "d", "name": "Delta", "floor": 2, "x": 1.5, "y": -2},
]
EDGES: list[dict[str, Any]] = [
    {"from": "a", "to": "b", "steps": 3},
    {"from": "b", "to": "c", "steps": 4, "bidirectional": False},
    {"from": "c", "to": "d", "steps": 5, "via": "stairs"},
]


def graph() -> BuildingGraph:
    return BuildingGraph.from_spec(NODES, EDGES)


def test_places_keep_spec_order_and_fields() -> None:
    g = graph()
    assert g.tags == ("a", "b", "c", "d")
    assert len(g) == 4 and "a" in g and "z" not in g
    assert g.place("a") == Place("a", "Alpha", 1, 0.0, 0.0)
    assert g.place("b") == Place("b", "Bravo", 1, None, None)
    assert g.place("d").x == 1.5 and g.place("d").y == -2.0
    assert g.place("a").has_position and not g.place("c").has_position


def test_bidirectional_by_default_and_one_way_when_asked() -> None:
    g = graph()
    assert g.neighbours("a") == ("b",)
    assert g.neighbours("b") == ("a", "c")
    assert g.neighbours("c") == ("d",)  # b -> c is one way
    assert g.neighbours("c", directed=False) == ("b", "d")
    assert g.links("c") == (Link("c", "d", 5, "stairs"),)
    assert g.link("d", "c") == Link("d", "c", 5, "stairs")
    assert g.link("c", "b") is None


def test_are_adjacent_ignores_direction_unless_asked() -> None:
    g = graph()
    assert g.are_adjacent("c", "b")
    assert not g.are_adjacent("c", "b", directed=True)
    assert g.are_adjacent("b", "c", directed=True)
    assert not g.are_adjacent("a", "c")
    assert not g.are_adjacent("a", "a")


def test_hops_breadth_first() -> None:
    g = graph()
    assert g.hops("a", "a") == 0
    assert g.hops("a", "b") == 1
    assert g.hops("a", "d") == 3
    assert g.hops("d", "a") == 3
    assert g.hops("d", "a", directed=True) is None  # c -> b is not allowed
    assert g.hops("a", "d", max_hops=2) is None
    assert g.hops("a", "d", max_hops=3) == 3
    assert g.hops("a", "b", max_hops=0) is None


def test_disconnected_hops_is_none() -> None:
    g = BuildingGraph.from_spec(NODES + [{"tag": "e", "name": "Echo"}], EDGES)
    assert g.hops("a", "e") is None
    assert g.neighbours("e") == ()


def test_parallel_edges_keep_the_cheapest() -> None:
    edges = [
        {"from": "a", "to": "b", "steps": 9},
        {"from": "b", "to": "a", "steps": 4, "bidirectional": False},
        {"from": "a", "to": "b", "steps": 6, "via": "elevator"},
        {"from": "a", "to": "b", "steps": 6, "via": "stairs", "bidirectional": False},
    ]
    g = BuildingGraph.from_spec(NODES[:2], edges)
    assert g.link("a", "b") == Link("a", "b", 6, "stairs")
    assert g.link("b", "a") == Link("b", "a", 4, "walk")


def test_links_and_neighbours_are_sorted_whatever_the_spec_order() -> None:
    """links() and neighbours() promise target-tag order, not spec order: callers list them
    to a mapper and compare them across uploads of one graph in another order. Eight
    neighbours, so that a set's own order is almost never the sorted one by chance."""
    spokes = ["h", "g", "f", "e", "d", "c", "b", "a"]  # the spec lists them backwards
    nodes = [{"tag": "hub", "name": "Hub"}, *({"tag": t, "name": t.upper()} for t in spokes)]
    edges = [{"from": t, "to": "hub", "steps": 1, "bidirectional": t in "aceg"} for t in spokes]
    edges += [{"from": "hub", "to": t, "steps": 2, "bidirectional": False} for t in "hdb"]
    g = BuildingGraph.from_spec(nodes, edges)
    assert g.neighbours("hub") == ("a", "b", "c", "d", "e", "g", "h")  # out: a c e g both ways; b d h one way
    assert [link.target for link in g.links("hub")] == ["a", "b", "c", "d", "e", "g", "h"]
    assert g.neighbours("hub", directed=False) == ("a", "b", "c", "d", "e", "f", "g", "h")
    assert g.neighbours("f") == ("hub",) and g.neighbours("f", directed=False) == ("hub",)


def test_unknown_tags_are_not_found() -> None:
    g = graph()
    for call in (
        lambda: g.place("zz"),
        lambda: g.neighbours("zz"),
        lambda: g.are_adjacent("a", "zz"),
        lambda: g.hops("zz", "a"),
        lambda: g.link("a", "zz"),
    ):
        with pytest.raises(NotFound, match="unknown tag 'zz'"):
            call()


def _bad(path: str, value: Any, *, delete: bool = False) -> tuple[list, list]:
    """A copy of NODES/EDGES with ``path`` ("nodes.2.floor") set to ``value`` or deleted."""
    spec = {"nodes": copy.deepcopy(NODES), "edges": copy.deepcopy(EDGES)}
    part, index, key = path.split(".")
    if delete:
        del spec[part][int(index)][key]
    else:
        spec[part][int(index)][key] = value
    return spec["nodes"], spec["edges"]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        (_bad("nodes.2.tag", "a"), "nodes[2]: duplicate tag 'a'"),
        (_bad("nodes.1.tag", ""), "nodes[1]: tag must be a non-empty string, got ''"),
        # Blank is empty: a stored "   " tag could never be typed back or told from another.
        (_bad("nodes.1.tag", "   "), "nodes[1]: tag must be a non-empty string, got '   '"),
        (_bad("nodes.1.tag", None, delete=True), "nodes[1]: tag must be a non-empty string, got null"),
        (_bad("nodes.3.name", 7), "nodes[3]: name must be a non-empty string, got 7"),
        (_bad("nodes.0.floor", "2"), "nodes[0]: floor must be an integer or null, got '2'"),
        (_bad("nodes.0.floor", 1.0), "nodes[0]: floor must be an integer or null, got 1.0"),
        (_bad("nodes.0.floor", True), "nodes[0]: floor must be an integer or null, got true"),
        (_bad("nodes.0.x", float("nan")), "nodes[0]: x must be a finite number or null, got nan"),
        (_bad("nodes.0.y", None), "nodes[0]: x and y must be given together"),
        (_bad("nodes.0.x", 1e308), "nodes[0]: x must be at most 1e+09 in absolute value, got 1e+308"),
        (_bad("nodes.3.y", -1_000_000_001), "nodes[3]: y must be at most 1e+09 in absolute value, got -1000000001"),
        (_bad("edges.2.to", "x"), "edges[2]: unknown tag 'x' in 'to'"),
        (_bad("edges.0.from", "x"), "edges[0]: unknown tag 'x' in 'from'"),
        (_bad("edges.1.from", None, delete=True), "edges[1]: 'from' must be a tag, got null"),
        (_bad("edges.1.to", "b"), "edges[1]: self-loop on 'b'; 'from' and 'to' must differ"),
        (_bad("edges.2.steps", 0), "edges[2]: steps must be a positive integer, got 0"),
        (_bad("edges.2.steps", -3), "edges[2]: steps must be a positive integer, got -3"),
        (_bad("edges.0.steps", 2.5), "edges[0]: steps must be a positive integer, got 2.5"),
        (_bad("edges.0.steps", True), "edges[0]: steps must be a positive integer, got true"),
        (_bad("edges.0.steps", None, delete=True), "edges[0]: steps must be a positive integer, got null"),
        (_bad("edges.1.via", "lift"), "edges[1]: via must be walk, stairs or elevator, got 'lift'"),
        (_bad("edges.1.bidirectional", "yes"), "edges[1]: bidirectional must be true or false, got 'yes'"),
    ],
)
def test_validation_names_the_offending_entry(spec: tuple[list, list], message: str) -> None:
    nodes, edges = spec
    with pytest.raises(InvalidGraph) as caught:
        validate_graph_spec(nodes, edges)
    assert caught.value.detail == message
    with pytest.raises(InvalidGraph):
        BuildingGraph.from_spec(nodes, edges)


@pytest.mark.parametrize(
    ("nodes", "edges", "message"),
    [
        ({"tag": "a"}, [], "nodes must be a list"),
        (NODES, "a-b", "edges must be a list"),
        ([*NODES, "e"], [], "nodes[4]: must be an object, got 'e'"),
        (NODES, [None], "edges[0]: must be an object, got null"),
    ],
)
def test_validation_of_the_containers(nodes: Any, edges: Any, message: str) -> None:
    with pytest.raises(InvalidGraph) as caught:
        validate_graph_spec(nodes, edges)
    assert caught.value.detail == message


def test_valid_specs_pass() -> None:
    validate_graph_spec(NODES, EDGES)
    validate_graph_spec([{"tag": "a", "name": "A", "x": -MAX_COORDINATE, "y": MAX_COORDINATE}], [])
    validate_graph_spec([], [])
    validate_graph_spec(NODES, [{"from": "a", "to": "b", "steps": 1, "via": "walk", "extra": 1}])


def test_invalid_graph_is_a_422_body() -> None:
    with pytest.raises(InvalidGraph) as caught:
        validate_graph_spec(*_bad("edges.2.steps", 0))
    assert caught.value.status_code == 422
    assert caught.value.to_body() == {
        "error": "invalid_graph",
        "detail": "edges[2]: steps must be a positive integer, got 0",
    }
