"""services.graph.validate_graph at its documented limits, without a database."""

from __future__ import annotations

import pytest

from app.errors import InvalidGraph
from app.services.graph import MAX_EDGES, MAX_NODES, MAX_STEPS, EdgeSpec, NodeSpec, validate_graph


def _ring(n_nodes: int, n_edges: int, steps: int = 1) -> tuple[list[NodeSpec], list[EdgeSpec]]:
    """n_nodes places and n_edges edges, each pair joined once: the ring, then chords 2, 3, ...
    places apart (fewer than n_nodes / 2 rounds)."""
    nodes = [NodeSpec(f"n{i}", f"N{i}") for i in range(n_nodes)]
    edges = [EdgeSpec(f"n{i % n_nodes}", f"n{(i + 1 + i // n_nodes) % n_nodes}", steps) for i in range(n_edges)]
    return nodes, edges


def test_a_graph_exactly_at_the_size_limits_is_accepted() -> None:
    """MAX_NODES and MAX_EDGES are what a graph may have ("at most"), as the API schema
    lets through: a building mapped to exactly the limit must not be refused."""
    validate_graph(*_ring(MAX_NODES, MAX_EDGES))
    with pytest.raises(InvalidGraph, match=f"at most {MAX_NODES} nodes, got {MAX_NODES + 1}"):
        validate_graph(*_ring(MAX_NODES + 1, 0))
    with pytest.raises(InvalidGraph, match=f"at most {MAX_EDGES} edges, got {MAX_EDGES + 1}"):
        validate_graph(*_ring(3, MAX_EDGES + 1))


def test_steps_are_bounded_by_max_steps() -> None:
    """Only this check bounds an edge's steps (neither the API schema nor the readers'
    validate_graph_spec do): past it a graph would be stored with steps an INTEGER column
    of PostgreSQL cannot hold, and routes would sum them into absurd figures."""
    validate_graph(*_ring(2, 1, steps=MAX_STEPS))
    with pytest.raises(InvalidGraph) as caught:
        validate_graph(*_ring(2, 1, steps=MAX_STEPS + 1))
    assert caught.value.detail == f"edges[0] ('n0' -> 'n1'): steps must be at most {MAX_STEPS}, got {MAX_STEPS + 1}"
    assert caught.value.extra == {"edge": 0}


@pytest.mark.parametrize("other", ["f1/cafe\u0301", "\uff461/caf\u00e9"], ids=["decomposed", "fullwidth"])
def test_two_tags_equal_in_unicode_form_are_refused(other: str) -> None:
    """A composed "f1/café" and a decomposed or fullwidth one look and sound the same: two
    places so tagged would be reached by whichever form the user's keyboard typed."""
    nodes = [NodeSpec("f1/caf\u00e9", "Cafe east"), NodeSpec("f1/hall", "Hall"), NodeSpec(other, "Cafe west")]
    with pytest.raises(InvalidGraph) as caught:
        validate_graph(nodes, [])
    assert caught.value.detail == f"nodes[2]: the tag {ascii(other)} is the tag 'f1/caf\\xe9' in another Unicode form"
    assert caught.value.extra == {"node": 2, "tag": other}
    validate_graph(nodes[:2] + [NodeSpec("f1/cafe", "Cafe west")], [])  # a plain "cafe" is another tag


@pytest.mark.parametrize(
    "tag, code_point",
    [
        ("a\u200bb", "U+200B (ZERO WIDTH SPACE)"),
        ("exit\u202etixe", "U+202E (RIGHT-TO-LEFT OVERRIDE)"),
        ("\ufefflift", "U+FEFF (ZERO WIDTH NO-BREAK SPACE)"),
        ("caf\u200de", "U+200D (ZERO WIDTH JOINER)"),
        ("f1/\u2066hall", "U+2066 (LEFT-TO-RIGHT ISOLATE)"),
    ],
)
def test_a_tag_with_an_invisible_character_is_refused_naming_it(tag: str, code_point: str) -> None:
    """``a\u200bb`` shows and sounds as ``ab``: two such tags are two places told apart by
    luck, and U+202E shows a tag reversed. Refused as the control characters are."""
    nodes = [NodeSpec("ab", "A"), NodeSpec(tag, "Other")]
    with pytest.raises(InvalidGraph) as caught:
        validate_graph(nodes, [])
    assert caught.value.detail.startswith(
        f"nodes[1]: the tag {ascii(tag)} contains the invisible character {code_point}"
    )
    assert caught.value.extra == {"node": 1, "tag": tag}


def test_a_place_name_keeps_its_joiners() -> None:
    # Names are text some scripts write with a zero-width joiner or non-joiner; tags are identifiers.
    validate_graph([NodeSpec("f1/room", "\u0645\u06cc\u200c\u062e\u0648\u0627\u0647\u0645")], [])


def _pair(*edges: EdgeSpec) -> tuple[list[NodeSpec], list[EdgeSpec]]:
    return [NodeSpec("a", "A"), NodeSpec("b", "B"), NodeSpec("c", "C")], [EdgeSpec("b", "c", 3), *edges]


@pytest.mark.parametrize(
    "second, way",
    [
        (EdgeSpec("a", "b", 12), "'a' to 'b'"),  # the attack: 10 and 12 steps, routing took 10
        (EdgeSpec("a", "b", 10), "'a' to 'b'"),  # the same edge twice
        (EdgeSpec("b", "a", 10), "'b' to 'a'"),  # the way back, which the first already gives
        (EdgeSpec("b", "a", 10, bidirectional=False), "'b' to 'a'"),
        (EdgeSpec("a", "b", 10, via="stairs"), "'a' to 'b'"),
    ],
)
def test_two_edges_for_one_way_between_two_places_are_refused_naming_both(second: EdgeSpec, way: str) -> None:
    nodes, edges = _pair(EdgeSpec("a", "b", 10), second)
    with pytest.raises(InvalidGraph) as caught:
        validate_graph(nodes, edges)
    assert caught.value.detail.startswith(
        f"edges[1] ('a' <-> 'b', 10 steps, walk) and edges[2] ('{second.from_tag}' "
        f"{'<->' if second.bidirectional else '->'} '{second.to_tag}', {second.steps} steps, {second.via}) "
        f"both lead from {way}"
    )
    assert caught.value.extra == {"edges": [1, 2]}


def test_one_way_edges_may_give_the_two_directions_apart() -> None:
    # Up a ramp and down it can take different steps: two one-way edges, one per direction.
    validate_graph(*_pair(EdgeSpec("a", "b", 10, bidirectional=False), EdgeSpec("b", "a", 14, bidirectional=False)))
