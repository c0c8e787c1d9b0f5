"""The building graph: nodes (places, by tag) and edges (measured in steps).

``replace_graph`` validates the whole document first and names the offending entry, with
the checks of ``app.navigation`` too, run on the very spec ``graph_spec`` gives the graph's
readers (``services.localization.load_graph``): a graph stored is a graph that can be read.
Nodes whose tag persists keep their id, so their images stay attached. Every replacement
counts up the building's ``graph_version``, in the same transaction, so a server that
keeps a graph it read (``services.localization.GraphCache``) sees that it changed.
The write itself is a few SQL statements prepared before the building is held
(``_GraphWrite``), so the write lock is held for the database's own work only.
"""

from __future__ import annotations

import unicodedata
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.engine import Dialect
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.errors import Conflict, InvalidGraph, NotFound
from app.models import VIA_VALUES, Building, Edge, Node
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


@dataclass(frozen=True)
class _GraphWrite:
    """A graph replacement as plain SQL statements with their parameters, made before the
    write lock is taken; ``run`` only sends them. Tags are turned into node ids by the
    database (joins on the building's unique tags), so nothing waits on Python meanwhile.
    The rows travel as ``_Rows`` (VALUES lists on SQLite, arrays on PostgreSQL)."""

    nodes: list[NodeSpec]
    edges: list[EdgeSpec]
    kept_with_images: tuple[str, tuple]
    statements: list[tuple[str, tuple]]
    stored_order: tuple[str, tuple]

    @classmethod
    def prepare(cls, session: Session, building_id: int, nodes: list[NodeSpec], edges: list[EdgeSpec]) -> _GraphWrite:
        rows = _Rows(session.get_bind().dialect)
        mark, b = rows.mark, building_id
        # The nodes this graph removes: every one of the building's whose tag it lacks.
        gone, gone_params = rows.not_in([node.tag for node in nodes])
        with_images = (
            "SELECT n.tag, COUNT(i.id) FROM nodes n JOIN images i ON i.node_id = n.id "
            f"WHERE n.building_id = {mark}{gone.format('n.tag')} GROUP BY n.tag ORDER BY n.tag",
            (b, *gone_params),
        )
        statements: list[tuple[str, tuple]] = [
            (f"DELETE FROM edges WHERE building_id = {mark}", (b,)),
            (f"DELETE FROM nodes WHERE building_id = {mark}{gone.format('tag')}", (b, *gone_params)),
        ]
        node_rows = [(n.tag, n.name, n.floor, n.x, n.y) for n in nodes]
        for source, params in rows.chunks(_NODE_COLUMNS, node_rows):
            statements.append(
                (
                    "UPDATE nodes SET name = v.name, floor = v.floor, x = v.x, y = v.y "
                    f"FROM {source} AS v WHERE nodes.building_id = {mark} AND nodes.tag = v.tag",
                    (*params, b),
                )
            )
            statements.append(
                (
                    "INSERT INTO nodes (building_id, tag, name, floor, x, y) "
                    f"SELECT {mark}, v.tag, v.name, v.floor, v.x, v.y FROM {source} AS v WHERE NOT EXISTS "
                    f"(SELECT 1 FROM nodes n WHERE n.building_id = {mark} AND n.tag = v.tag) ORDER BY v.ord",
                    (b, *params, b),
                )
            )
        edge_rows = [(e.from_tag, e.to_tag, e.steps, e.via, e.bidirectional) for e in edges]
        for source, params in rows.chunks(_EDGE_COLUMNS, edge_rows):
            statements.append(
                (
                    "INSERT INTO edges (building_id, from_node_id, to_node_id, steps, via, bidirectional) "
                    f"SELECT {mark}, a.id, z.id, v.steps, v.via, v.bidirectional FROM {source} AS v "
                    f"JOIN nodes a ON a.building_id = {mark} AND a.tag = v.from_tag "
                    f"JOIN nodes z ON z.building_id = {mark} AND z.tag = v.to_tag ORDER BY v.ord",
                    (b, *params, b, b),
                )
            )
        order = (f"SELECT tag FROM nodes WHERE building_id = {mark} ORDER BY id", (b,))
        return cls(nodes, edges, with_images, statements, order)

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


#: (column, SQL type) of the rows ``_GraphWrite`` sends; each row source adds ``ord``, its position.
_NODE_COLUMNS = (("tag", "TEXT"), ("name", "TEXT"), ("floor", "INTEGER"), ("x", "FLOAT8"), ("y", "FLOAT8"))
_EDGE_COLUMNS = (
    ("from_tag", "TEXT"),
    ("to_tag", "TEXT"),
    ("steps", "INTEGER"),
    ("via", "TEXT"),
    ("bidirectional", "BOOLEAN"),
)
#: Rows a SQLite statement carries (6 parameters each): within its 32,766.
_ROWS_A_STATEMENT = 1000


class _Rows:
    """Many rows as a subquery of named columns: on SQLite a VALUES list (1,000 rows a
    statement), on PostgreSQL one array a column (``unnest``), which it plans in
    milliseconds where a 1,000-row VALUES list took it 200 ms a statement."""

    def __init__(self, dialect: Dialect) -> None:
        self.postgresql = dialect.name == "postgresql"
        self.mark = "%s" if dialect.paramstyle != "qmark" else "?"

    def chunks(self, columns: Sequence[tuple[str, str]], rows: list[tuple]) -> Iterator[tuple[str, tuple]]:
        """(subquery, its parameters) for ``rows`` (tuples in ``columns`` order), in pieces."""
        names = [name for name, _ in columns]
        if self.postgresql:
            if rows:
                arrays = tuple(list(column) for column in zip(*rows, strict=True))
                unnest = ", ".join(f"{self.mark}::{kind}[]" for _, kind in columns)
                yield f"(SELECT * FROM unnest({unnest}) WITH ORDINALITY AS u({', '.join(names)}, ord))", arrays
            return
        one = "(" + ", ".join([self.mark] * (len(columns) + 1)) + ")"
        # SQLite names a VALUES list's columns column1, column2, ...: the subquery names them.
        named = ", ".join(f"column{i} AS {name}" for i, name in enumerate([*names, "ord"], 1))
        for start in range(0, len(rows), _ROWS_A_STATEMENT):
            chunk = rows[start : start + _ROWS_A_STATEMENT]
            values = "VALUES " + ", ".join([one] * len(chunk))
            params = tuple(value for i, row in enumerate(chunk, start) for value in (*row, i))
            yield f"(SELECT {named} FROM ({values}))", params

    def not_in(self, values: list[str]) -> tuple[str, tuple]:
        """(`` AND {} NOT IN ...``, its parameters): ``{}`` is for the column."""
        if not values:
            return "", ()
        if self.postgresql:
            return f" AND NOT ({{}} = ANY({self.mark}::text[]))", (values,)
        return f" AND {{}} NOT IN ({', '.join([self.mark] * len(values))})", tuple(values)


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
