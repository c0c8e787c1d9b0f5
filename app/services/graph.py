"""The building graph: nodes (places, by tag) and edges (measured in steps).

``replace_graph`` validates the whole document first and names the offending entry, with
the checks of ``app.navigation`` too, run on the very spec ``graph_spec`` gives the graph's
readers (``services.localization.load_graph``): a graph stored is a graph that can be read.
Nodes whose tag persists keep their id, so their images stay attached. Every replacement
counts up the building's ``graph_version``, in the same transaction, so a server that
keeps a graph it read (``services.localization.GraphCache``) sees that it changed.
"""

from __future__ import annotations

import unicodedata
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.errors import Conflict, InvalidGraph, NotFound
from app.models import VIA_VALUES, Building, Edge, Image, Node
from app.navigation.graph import MAX_EDGES, MAX_NODES, MAX_STEPS, validate_graph_spec
from app.services.buildings import hold_building
from app.services.names import control_character, format_character

__all__ = [
    "MAX_STEPS",
    "MAX_NODES",
    "MAX_EDGES",
    "NodeSpec",
    "EdgeSpec",
    "specs_of",
    "validate_graph",
    "graph_spec",
    "replace_graph",
    "extend_graph",
    "get_graph",
    "node_by_tag",
    "nodes_by_tag",
]


@dataclass(frozen=True)
class NodeSpec:
    tag: str
    name: str
    floor: int | None = None
    x: float | None = None
    y: float | None = None


@dataclass(frozen=True)
class EdgeSpec:
    from_tag: str
    to_tag: str
    steps: int
    via: str = "walk"
    bidirectional: bool = True


def graph_spec(
    nodes: Iterable[NodeSpec | Node], edges: Iterable[tuple[EdgeSpec | Edge, str, str]]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The graph in the JSON shape of ``app.navigation`` (nodes, edges), from nodes and
    (edge, from tag, to tag): what ``replace_graph`` checks and the graph's readers build."""
    return (
        [{"tag": n.tag, "name": n.name, "floor": n.floor, "x": n.x, "y": n.y} for n in nodes],
        [{"from": f, "to": t, "steps": e.steps, "via": e.via, "bidirectional": e.bidirectional} for e, f, t in edges],
    )


def specs_of(document: Any) -> tuple[list[NodeSpec], list[EdgeSpec]]:
    """The nodes and edges of a graph document, as ``replace_graph`` takes them: anything
    with ``nodes`` (tag, name, floor, x, y) and ``edges`` (from_, to, steps, via,
    bidirectional), as ``app.schemas.graph.GraphIn`` has them."""
    return (
        [NodeSpec(n.tag, n.name, n.floor, n.x, n.y) for n in document.nodes],
        [EdgeSpec(e.from_, e.to, e.steps, e.via, e.bidirectional) for e in document.edges],
    )


def _edge_label(i: int, edge: EdgeSpec) -> str:
    arrow = "<->" if edge.bidirectional else "->"
    return f"edges[{i}] ({edge.from_tag!r} {arrow} {edge.to_tag!r}, {edge.steps} steps, {edge.via})"


def validate_graph(nodes: Sequence[NodeSpec], edges: Sequence[EdgeSpec]) -> None:
    """What ``replace_graph`` checks before touching the database; ``InvalidGraph`` naming
    the bad entry (or the limit passed)."""
    if len(nodes) > MAX_NODES:
        raise InvalidGraph(f"a graph has at most {MAX_NODES} nodes, got {len(nodes)}", extra={"limit": MAX_NODES})
    if len(edges) > MAX_EDGES:
        raise InvalidGraph(f"a graph has at most {MAX_EDGES} edges, got {len(edges)}", extra={"limit": MAX_EDGES})
    for i, node in enumerate(nodes):
        if not node.tag.strip():
            raise InvalidGraph(f"nodes[{i}]: the tag must not be empty")
        # Here, on the way in, not in the readers' validate_graph_spec below: a graph stored
        # before this check must still be read (localize, route and training read it).
        for field, text in (("tag", node.tag), ("name", node.name)):
            control = control_character(text)
            if control is not None:
                raise InvalidGraph(
                    f"nodes[{i}]: the {field} {text!r} contains the control character {control}", extra={"node": i}
                )
        invisible = format_character(node.tag)
        if invisible is not None:
            # ascii(): the character does not show, so the message spells the tag's code points.
            raise InvalidGraph(
                f"nodes[{i}]: the tag {ascii(node.tag)} contains the invisible character {invisible}; "
                "a tag is typed and compared as it shows",
                extra={"node": i, "tag": node.tag},
            )
    duplicates = [tag for tag, n in Counter(node.tag for node in nodes).items() if n > 1]
    if duplicates:
        raise InvalidGraph(f"duplicate node tag {duplicates[0]!r}", extra={"tag": duplicates[0]})
    # Tags equal in NFKC form (a composed and a decomposed "café", a fullwidth letter) look
    # and sound the same, and a phone's keyboard types either: such two places could only be
    # told apart by luck. On the way in, as the control characters above.
    forms: dict[str, str] = {}
    for i, node in enumerate(nodes):
        form = unicodedata.normalize("NFKC", node.tag)
        if form in forms:
            # ascii(): the two look the same, so the message shows their code points.
            raise InvalidGraph(
                f"nodes[{i}]: the tag {ascii(node.tag)} is the tag {ascii(forms[form])} in another Unicode form",
                extra={"node": i, "tag": node.tag},
            )
        forms[form] = node.tag
    tags = {node.tag for node in nodes}
    # Each way between two places is given once: the graph keeps one link per direction (the
    # fewest steps), so a second edge was stored and then silently ignored by routing.
    ways: dict[tuple[str, str], int] = {}
    for i, edge in enumerate(edges):
        label = f"edges[{i}] ({edge.from_tag!r} -> {edge.to_tag!r})"
        for end in (edge.from_tag, edge.to_tag):
            if end not in tags:
                raise InvalidGraph(f"{label}: unknown tag {end!r}", extra={"edge": i, "tag": end})
        if edge.from_tag == edge.to_tag:
            raise InvalidGraph(f"{label}: an edge must join two different nodes", extra={"edge": i})
        if edge.steps <= 0:
            raise InvalidGraph(f"{label}: steps must be > 0, got {edge.steps}", extra={"edge": i})
        if edge.steps > MAX_STEPS:
            raise InvalidGraph(f"{label}: steps must be at most {MAX_STEPS}, got {edge.steps}", extra={"edge": i})
        if edge.via not in VIA_VALUES:
            raise InvalidGraph(f"{label}: via must be one of {', '.join(VIA_VALUES)}", extra={"edge": i})
        directions = [(edge.from_tag, edge.to_tag)] + ([(edge.to_tag, edge.from_tag)] if edge.bidirectional else [])
        for way in directions:
            j = ways.setdefault(way, i)
            if j != i:
                raise InvalidGraph(
                    f"{_edge_label(j, edges[j])} and {_edge_label(i, edge)} both lead from {way[0]!r} to {way[1]!r}; "
                    "give each way between two places once (one edge, bidirectional or not, per direction)",
                    extra={"edges": [j, i]},
                )
    # The rest (a blank name, x without y, ...) as the readers check it, so the two cannot disagree.
    validate_graph_spec(*graph_spec(nodes, ((edge, edge.from_tag, edge.to_tag) for edge in edges)))


def _flush_replacement(session: Session) -> None:
    try:
        session.flush()
    except IntegrityError as exc:  # an image uploaded to a removed node meanwhile (PostgreSQL)
        raise Conflict("the building's images changed during this graph replacement; retry the request") from exc


def _hold_graph(session: Session, building_id: int) -> None:
    """Count the building's graph version up, first in a replacement (``hold_building``):
    replacements at once run one after the other and each reads the graph the one before
    left. (Read first, two saves of one graph that adds a node both inserted it, and one
    was a 500.) In SQL, not read and written back: two replacements at once each count."""
    hold_building(session, building_id, graph_version=Building.graph_version + 1)


def replace_graph(session: Session, building_id: int, nodes: list[NodeSpec], edges: list[EdgeSpec]) -> None:
    """Replace the building's graph. Raises ``InvalidGraph`` naming the bad entry."""
    validate_graph(nodes, edges)
    _hold_graph(session, building_id)
    _write_graph(session, building_id, nodes, edges)


def extend_graph(session: Session, building_id: int, nodes: list[NodeSpec], edges: list[EdgeSpec]) -> None:
    """Add places, and edges that reach them, to the graph as it stands once this
    transaction holds it. A replacement committed meanwhile is kept; read before and
    written back whole, it was undone (a walk's new place saved beside a graph upload)."""
    _hold_graph(session, building_id)
    current_nodes, current_edges = get_graph(session, building_id)
    nodes = [NodeSpec(n.tag, n.name, n.floor, n.x, n.y) for n in current_nodes] + list(nodes)
    edges = [EdgeSpec(a, b, e.steps, e.via, e.bidirectional) for e, a, b in current_edges] + list(edges)
    validate_graph(nodes, edges)
    _write_graph(session, building_id, nodes, edges)


def _write_graph(session: Session, building_id: int, nodes: list[NodeSpec], edges: list[EdgeSpec]) -> None:
    existing = {node.tag: node for node in session.scalars(select(Node).where(Node.building_id == building_id))}
    wanted = {node.tag for node in nodes}
    removed = [node for tag, node in existing.items() if tag not in wanted]
    if removed:
        counts = dict(
            session.execute(
                select(Image.node_id, func.count(Image.id))
                .where(Image.node_id.in_([node.id for node in removed]))
                .group_by(Image.node_id)
            ).all()
        )
        for node in removed:
            if counts.get(node.id):
                raise InvalidGraph(
                    f"node {node.tag!r} still has {counts[node.id]} images; delete them before removing the node",
                    extra={"tag": node.tag},
                )
    session.execute(delete(Edge).where(Edge.building_id == building_id))
    for node in removed:
        session.delete(node)
    ids: dict[str, Node] = {}
    for spec in nodes:
        node = existing.get(spec.tag)
        if node is None:
            node = Node(building_id=building_id, tag=spec.tag)
            session.add(node)
        node.name, node.floor, node.x, node.y = spec.name, spec.floor, spec.x, spec.y
        ids[spec.tag] = node
    _flush_replacement(session)
    for spec in edges:
        session.add(
            Edge(
                building_id=building_id,
                from_node_id=ids[spec.from_tag].id,
                to_node_id=ids[spec.to_tag].id,
                steps=spec.steps,
                via=spec.via,
                bidirectional=spec.bidirectional,
            )
        )
    _flush_replacement(session)


#: Reads of a graph that kept changing under them before ``get_graph`` gives up.
_GRAPH_READS = 5


def get_graph(session: Session, building_id: int) -> tuple[list[Node], list[tuple[Edge, str, str]]]:
    """(nodes by id, [(edge, from tag, to tag)]), as one replacement left them.

    Nodes and edges are two statements, and a replacement can commit between them
    (PostgreSQL reads each statement's own snapshot, and so does SQLite outside a write):
    such a read gave edges whose nodes it had not read, a 500. The building's graph
    version, counted up in every replacement's transaction, is read before and after;
    when it moved, the graph is read again. ``Conflict`` if it kept moving."""
    version = select(Building.graph_version).where(Building.id == building_id)
    # populate_existing: a second read must not keep the first one's objects as they were.
    node_query = (
        select(Node).where(Node.building_id == building_id).order_by(Node.id).execution_options(populate_existing=True)
    )
    edge_query = (
        select(Edge).where(Edge.building_id == building_id).order_by(Edge.id).execution_options(populate_existing=True)
    )
    for _ in range(_GRAPH_READS):
        before = session.scalar(version)
        nodes = list(session.scalars(node_query))
        tag_of = {node.id: node.tag for node in nodes}
        rows = list(session.scalars(edge_query))
        if session.scalar(version) == before and all(e.from_node_id in tag_of and e.to_node_id in tag_of for e in rows):
            return nodes, [(edge, tag_of[edge.from_node_id], tag_of[edge.to_node_id]) for edge in rows]
    raise Conflict(f"building {building_id}'s graph kept changing while it was read; retry")


def nodes_by_tag(session: Session, building_id: int) -> dict[str, Node]:
    return {node.tag: node for node in session.scalars(select(Node).where(Node.building_id == building_id))}


def node_by_tag(session: Session, building_id: int, tag: str) -> Node:
    node = session.scalar(select(Node).where(Node.building_id == building_id, Node.tag == tag))
    if node is None:
        raise NotFound(f"tag {tag!r} is not a node of building {building_id}; PUT the graph first")
    return node
