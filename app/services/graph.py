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

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.errors import Conflict, InvalidGraph, NotFound
from app.models import VIA_VALUES, Building, Edge, Node
from app.navigation.graph import MAX_EDGES, MAX_NODES, MAX_STEPS, validate_graph_spec
from app.services.buildings import hold_building
from app.text import control_character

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
    # The rest (a blank name, x without y, ...) as the readers check it, so the two cannot disagree.
    validate_graph_spec(*graph_spec(nodes, ((edge, edge.from_tag, edge.to_tag) for edge in edges)))


def _hold_graph(session: Session, building_id: int) -> None:
    """Count the building's graph version up, first in a replacement (``hold_building``):
    replacements at once run one after the other and each reads the graph the one before
    left. (Read first, two saves of one graph that adds a node both inserted it, and one
    was a 500.) In SQL, not read and written back: two replacements at once each count."""
    hold_building(session, building_id, graph_version=Building.graph_version + 1)


def replace_graph(
    session: Session, building_id: int, nodes: list[NodeSpec], edges: list[EdgeSpec]
) -> tuple[list[NodeSpec], list[tuple[EdgeSpec, str, str]]]:
    """Replace the building's graph; returns it as stored, in ``get_graph``'s shape and
    order, so that no caller reads it back while the write lock is held. Raises
    ``InvalidGraph`` naming the bad entry.

    Everything is checked and every statement prepared before the write lock is taken:
    with one ORM object per row, the largest graph held it for seconds (six replacements
    at once got five 503s), and Python work under the lock stalls behind every other
    request's for the GIL."""
    validate_graph(nodes, edges)
    plan = _GraphWrite.prepare(session, building_id, nodes, edges)
    _hold_graph(session, building_id)
    return plan.run(session)


def extend_graph(session: Session, building_id: int, nodes: list[NodeSpec], edges: list[EdgeSpec]) -> None:
    """Add places, and edges that reach them, to the graph as it stands once this
    transaction holds it. A replacement committed meanwhile is kept; read before and
    written back whole, it was undone (a walk's new place saved beside a graph upload)."""
    _hold_graph(session, building_id)
    current_nodes, current_edges = get_graph(session, building_id)
    nodes = [NodeSpec(n.tag, n.name, n.floor, n.x, n.y) for n in current_nodes] + list(nodes)
    edges = [EdgeSpec(a, b, e.steps, e.via, e.bidirectional) for e, a, b in current_edges] + list(edges)
    validate_graph(nodes, edges)
    _GraphWrite.prepare(session, building_id, nodes, edges).run(session)


#: Rows a statement carries (6 parameters each): within SQLite's 32,766 and PostgreSQL's 65,535.
_ROWS_A_STATEMENT = 1000


@dataclass(frozen=True)
class _GraphWrite:
    """A graph replacement as plain SQL statements with their parameters, made before the
    write lock is taken; ``run`` only sends them. Tags are turned into node ids by the
    database (joins on the building's unique tags), so nothing waits on Python meanwhile.
    VALUES columns are ``column1``... in both SQLite and PostgreSQL; the casts give
    PostgreSQL a type for a column whose every value is NULL."""

    building_id: int
    nodes: list[NodeSpec]
    edges: list[EdgeSpec]
    kept_with_images: tuple[str, tuple]
    statements: list[tuple[str, tuple]]
    stored_order: tuple[str, tuple]

    @classmethod
    def prepare(cls, session: Session, building_id: int, nodes: list[NodeSpec], edges: list[EdgeSpec]) -> _GraphWrite:
        mark = "?" if session.get_bind().dialect.paramstyle == "qmark" else "%s"
        b = building_id
        tags = tuple(node.tag for node in nodes)
        # The nodes this graph removes: every one of the building's whose tag it lacks.
        gone = f" AND {{}}tag NOT IN ({', '.join([mark] * len(tags))})" if tags else ""
        with_images = (
            "SELECT n.tag, COUNT(i.id) FROM nodes n JOIN images i ON i.node_id = n.id "
            f"WHERE n.building_id = {mark}{gone.format('n.')} GROUP BY n.tag ORDER BY n.tag",
            (b, *tags),
        )
        statements: list[tuple[str, tuple]] = [
            (f"DELETE FROM edges WHERE building_id = {mark}", (b,)),
            (f"DELETE FROM nodes WHERE building_id = {mark}{gone.format('')}", (b, *tags)),
        ]
        place = f"v.column2, CAST(v.column3 AS INTEGER), CAST(v.column4 AS {_FLOAT}), CAST(v.column5 AS {_FLOAT})"
        for start in range(0, len(nodes), _ROWS_A_STATEMENT):
            chunk = nodes[start : start + _ROWS_A_STATEMENT]
            values = _values(mark, len(chunk))
            params = tuple(x for i, n in enumerate(chunk, start) for x in (n.tag, n.name, n.floor, n.x, n.y, i))
            statements.append(
                (
                    f"UPDATE nodes SET name = v.column2, floor = CAST(v.column3 AS INTEGER), "
                    f"x = CAST(v.column4 AS {_FLOAT}), y = CAST(v.column5 AS {_FLOAT}) FROM ({values}) AS v "
                    f"WHERE nodes.building_id = {mark} AND nodes.tag = v.column1",
                    params + (b,),
                )
            )
            statements.append(
                (
                    f"INSERT INTO nodes (building_id, tag, name, floor, x, y) SELECT {mark}, v.column1, {place} "
                    f"FROM ({values}) AS v WHERE NOT EXISTS "
                    f"(SELECT 1 FROM nodes n WHERE n.building_id = {mark} AND n.tag = v.column1) ORDER BY v.column6",
                    (b, *params, b),
                )
            )
        for start in range(0, len(edges), _ROWS_A_STATEMENT):
            chunk = edges[start : start + _ROWS_A_STATEMENT]
            params = tuple(
                x
                for i, e in enumerate(chunk, start)
                for x in (e.from_tag, e.to_tag, e.steps, e.via, e.bidirectional, i)
            )
            statements.append(
                (
                    "INSERT INTO edges (building_id, from_node_id, to_node_id, steps, via, bidirectional) "
                    f"SELECT {mark}, a.id, z.id, v.column3, v.column4, v.column5 FROM ({_values(mark, len(chunk))}) AS v "
                    f"JOIN nodes a ON a.building_id = {mark} AND a.tag = v.column1 "
                    f"JOIN nodes z ON z.building_id = {mark} AND z.tag = v.column2 ORDER BY v.column6",
                    (b, *params, b, b),
                )
            )
        order = (f"SELECT tag FROM nodes WHERE building_id = {mark} ORDER BY id", (b,))
        return cls(building_id, nodes, edges, with_images, statements, order)

    def run(self, session: Session) -> tuple[list[NodeSpec], list[tuple[EdgeSpec, str, str]]]:
        """Send the statements (in the session's transaction, which holds the graph); the
        graph as ``get_graph`` reads it: nodes by id, edges in the order given."""
        connection = session.connection()
        for tag, count in connection.exec_driver_sql(*self.kept_with_images):
            raise InvalidGraph(
                f"node {tag!r} still has {count} images; delete them before removing the node", extra={"tag": tag}
            )
        try:
            for sql, params in self.statements:
                connection.exec_driver_sql(sql, params)
        except IntegrityError as exc:  # an image uploaded to a removed node meanwhile (PostgreSQL)
            raise Conflict("the building's images changed during this graph replacement; retry the request") from exc
        by_tag = {node.tag: node for node in self.nodes}
        stored = [by_tag[tag] for (tag,) in connection.exec_driver_sql(*self.stored_order)]
        return stored, [(e, e.from_tag, e.to_tag) for e in self.edges]


#: A float type name both SQLite and PostgreSQL read as double precision.
_FLOAT = "DOUBLE PRECISION"


def _values(mark: str, rows: int, columns: int = 6) -> str:
    """``VALUES (?, ...), ...`` for ``rows`` rows of ``columns`` parameters."""
    one = "(" + ", ".join([mark] * columns) + ")"
    return "VALUES " + ", ".join([one] * rows)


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
