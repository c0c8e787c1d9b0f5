"""services.graph.validate_graph at its documented limits, without a database."""

from __future__ import annotations

import pytest

from app.errors import InvalidGraph
from app.services.graph import MAX_EDGES, MAX_NODES, MAX_STEPS, EdgeSpec, NodeSpec, validate_graph


def _ring(n_nodes: int, n_edges: int, steps: int = 1) -> tuple[list[NodeSpec], list[EdgeSpec]]:
    """n_nodes places and n_edges edges around them (parallel edges once the ring is full)."""
    nodes = [NodeSpec(f"n{i}", f"N{i}") for i in range(n_nodes)]
    edges = [EdgeSpec(f"n{i % n_nodes}", f"n{(i + 1) % n_nodes}", steps) for i in range(n_edges)]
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
