"""The building graph: places (nodes) and the links a person can walk between them.

The API and the storage layer hand the graph over in its JSON shape::

    nodes: [{"tag": str, "name": str, "floor"?: int | null, "x"?: float | null, "y"?: float | null}]
    edges: [{"from": tag, "to": tag, "steps": int > 0,
             "via"?: "walk" | "stairs" | "elevator" = "walk", "bidirectional"?: bool = true}]

``validate_graph_spec`` checks that shape and raises ``InvalidGraph`` naming the first
offending entry (``"edges[5]: unknown tag 'x' in 'to'"``); ``BuildingGraph.from_spec``
validates and builds. Coordinates, when present, are in any planar unit with x to the
east and y to the north (see ``app.navigation.instructions``).

Between two places at most one directed link is kept: when the spec gives several
(parallel edges, or ``a->b`` plus a bidirectional ``b->a``), the one with the fewest
steps wins, ties broken walk < stairs < elevator. Routing and instructions rely on that.
A graph sent to the API cannot give several (``services.graph.validate_graph`` refuses
them); one stored before that check is read this way.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeGuard

from app.errors import InvalidGraph, NotFound

__all__ = [
    "VIAS",
    "MAX_COORDINATE",
    "MAX_STEPS",
    "MAX_NODES",
    "MAX_EDGES",
    "Place",
    "Link",
    "BuildingGraph",
    "validate_graph_spec",
]

#: The largest absolute ``x`` or ``y``. Any building fits well inside it, and it keeps the
#: differences and products of ``app.navigation.instructions`` far from overflowing.
MAX_COORDINATE = 1e9
#: The most steps one edge may carry.
MAX_STEPS = 1_000_000
#: The most nodes and edges a graph may have. Every route and every destination the user
#: names is worked out over the whole graph, per request; these bounds keep that cheap.
MAX_NODES = 5_000
MAX_EDGES = 20_000

#: The ways of getting from one place to the next, in tie-breaking order.
VIAS: tuple[str, ...] = ("walk", "stairs", "elevator")
_VIA_RANK = {via: rank for rank, via in enumerate(VIAS)}


@dataclass(frozen=True, slots=True)
class Place:
    """A node of the graph. ``floor``, ``x`` and ``y`` are ``None`` when unknown."""

    tag: str
    name: str
    floor: int | None = None
    x: float | None = None
    y: float | None = None

    @property
    def has_position(self) -> bool:
        """True when both coordinates are known."""
        return self.x is not None and self.y is not None

    @property
    def position(self) -> tuple[float, float] | None:
        """``(x, y)`` when both coordinates are known, else ``None``."""
        return (self.x, self.y) if self.x is not None and self.y is not None else None


@dataclass(frozen=True, slots=True)
class Link:
    """A directed way from ``source`` to ``target``, ``steps`` long, taken by ``via``."""

    source: str
    target: str
    steps: int
    via: str = "walk"


def _show(value: Any) -> str:
    """A short, JSON-flavoured rendering of a bad value for an error message."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_int(value: Any) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_coordinate(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _validate_nodes(nodes: Any) -> dict[str, int]:
    """Check the node list; answer {tag: index}."""
    if not isinstance(nodes, Sequence) or isinstance(nodes, (str, bytes)):
        raise InvalidGraph("nodes must be a list")
    seen: dict[str, int] = {}
    for i, node in enumerate(nodes):
        where = f"nodes[{i}]"
        if not isinstance(node, Mapping):
            raise InvalidGraph(f"{where}: must be an object, got {_show(node)}")
        tag = node.get("tag")
        if not isinstance(tag, str) or not tag.strip():
            raise InvalidGraph(f"{where}: tag must be a non-empty string, got {_show(tag)}")
        if tag in seen:
            raise InvalidGraph(f"{where}: duplicate tag {tag!r}")
        name = node.get("name")
        if not isinstance(name, str) or not name.strip():
            raise InvalidGraph(f"{where}: name must be a non-empty string, got {_show(name)}")
        floor = node.get("floor")
        if floor is not None and not _is_int(floor):
            raise InvalidGraph(f"{where}: floor must be an integer or null, got {_show(floor)}")
        for axis in ("x", "y"):
            value = node.get(axis)
            if value is not None and not _is_coordinate(value):
                raise InvalidGraph(f"{where}: {axis} must be a finite number or null, got {_show(value)}")
            if value is not None and abs(value) > MAX_COORDINATE:
                raise InvalidGraph(
                    f"{where}: {axis} must be at most {MAX_COORDINATE:g} in absolute value, got {_show(value)}"
                )
        if (node.get("x") is None) != (node.get("y") is None):
            raise InvalidGraph(f"{where}: x and y must be given together")
        seen[tag] = i
    return seen


def _validate_edges(edges: Any, tags: Mapping[str, int]) -> None:
    if not isinstance(edges, Sequence) or isinstance(edges, (str, bytes)):
        raise InvalidGraph("edges must be a list")
    for i, edge in enumerate(edges):
        where = f"edges[{i}]"
        if not isinstance(edge, Mapping):
            raise InvalidGraph(f"{where}: must be an object, got {_show(edge)}")
        for end in ("from", "to"):
            tag = edge.get(end)
            if not isinstance(tag, str) or not tag:
                raise InvalidGraph(f"{where}: {end!r} must be a tag, got {_show(tag)}")
            if tag not in tags:
                raise InvalidGraph(f"{where}: unknown tag {tag!r} in {end!r}")
        if edge["from"] == edge["to"]:
            raise InvalidGraph(f"{where}: self-loop on {edge['from']!r}; 'from' and 'to' must differ")
        steps = edge.get("steps")
        if not _is_int(steps) or steps <= 0:
            raise InvalidGraph(f"{where}: steps must be a positive integer, got {_show(steps)}")
        via = edge.get("via", "walk")
        if via not in _VIA_RANK:
            raise InvalidGraph(f"{where}: via must be walk, stairs or elevator, got {_show(via)}")
        bidirectional = edge.get("bidirectional", True)
        if not isinstance(bidirectional, bool):
            raise InvalidGraph(f"{where}: bidirectional must be true or false, got {_show(bidirectional)}")


def validate_graph_spec(nodes: Sequence[Mapping[str, Any]], edges: Sequence[Mapping[str, Any]]) -> None:
    """Check a graph in its API shape; raise ``InvalidGraph`` naming the first bad entry.

    Checks, in order: each node is an object with a non-empty string ``tag`` (unique) and
    ``name``, an integer-or-null ``floor``, ``x``/``y`` given together, each null or a finite
    number of at most ``MAX_COORDINATE`` in absolute value; each edge is an object whose
    ``from``/``to`` are known, different tags, with a positive integer ``steps``, a ``via``
    among walk/stairs/elevator and a boolean ``bidirectional``. Keys not listed here are
    ignored.
    """
    tags = _validate_nodes(nodes)
    _validate_edges(edges, tags)


def _better(new: Link, old: Link | None) -> bool:
    return old is None or (new.steps, _VIA_RANK[new.via]) < (old.steps, _VIA_RANK[old.via])


class BuildingGraph:
    """An immutable graph of the places of one building and the links between them.

    Build it with ``BuildingGraph.from_spec(nodes, edges)``. Unknown tags given to the
    methods below raise ``NotFound``.
    """

    __slots__ = ("_places", "_out", "_undirected")

    def __init__(self, places: Iterable[Place], links: Iterable[Link]) -> None:
        """Build from already-checked places and directed links (see ``from_spec``)."""
        self._places: dict[str, Place] = {place.tag: place for place in places}
        best: dict[tuple[str, str], Link] = {}
        for link in links:
            key = (link.source, link.target)
            if _better(link, best.get(key)):
                best[key] = link
        out: dict[str, dict[str, Link]] = {tag: {} for tag in self._places}
        undirected: dict[str, set[str]] = {tag: set() for tag in self._places}
        for (source, target), link in sorted(best.items()):
            out[source][target] = link
            undirected[source].add(target)
            undirected[target].add(source)
        self._out = {tag: tuple(targets.values()) for tag, targets in out.items()}
        self._undirected = {tag: tuple(sorted(near)) for tag, near in undirected.items()}

    @classmethod
    def from_spec(cls, nodes: Sequence[Mapping[str, Any]], edges: Sequence[Mapping[str, Any]]) -> BuildingGraph:
        """Validate a graph in its API shape (see the module docstring) and build it."""
        validate_graph_spec(nodes, edges)
        places = [
            Place(
                tag=node["tag"],
                name=node["name"],
                floor=node.get("floor"),
                x=None if node.get("x") is None else float(node["x"]),
                y=None if node.get("y") is None else float(node["y"]),
            )
            for node in nodes
        ]
        links: list[Link] = []
        for edge in edges:
            via = edge.get("via", "walk")
            links.append(Link(edge["from"], edge["to"], edge["steps"], via))
            if edge.get("bidirectional", True):
                links.append(Link(edge["to"], edge["from"], edge["steps"], via))
        return cls(places, links)

    # -- places ---------------------------------------------------------------------------
    @property
    def tags(self) -> tuple[str, ...]:
        """Every tag, in the order the spec listed the nodes."""
        return tuple(self._places)

    @property
    def places(self) -> tuple[Place, ...]:
        """Every place, in the order the spec listed the nodes."""
        return tuple(self._places.values())

    def __contains__(self, tag: object) -> bool:
        return tag in self._places

    def __len__(self) -> int:
        return len(self._places)

    def place(self, tag: str) -> Place:
        """The place tagged ``tag``; ``NotFound`` when there is none."""
        try:
            return self._places[tag]
        except KeyError:
            raise NotFound(f"unknown tag {tag!r}") from None

    def _check(self, tag: str) -> None:
        if tag not in self._places:
            raise NotFound(f"unknown tag {tag!r}")

    # -- links ----------------------------------------------------------------------------
    def links(self, tag: str) -> tuple[Link, ...]:
        """The directed links leaving ``tag``, sorted by target tag."""
        self._check(tag)
        return self._out[tag]

    def link(self, source: str, target: str) -> Link | None:
        """The directed link from ``source`` to ``target``, or ``None``."""
        for link in self.links(source):
            if link.target == target:
                return link
        self._check(target)
        return None

    def neighbours(self, tag: str, *, directed: bool = True) -> tuple[str, ...]:
        """Tags reachable from ``tag`` in one link, sorted.

        ``directed=True`` (the default) honours one-way edges: only places a person can
        walk *to*. ``directed=False`` also lists places with a link *into* ``tag``.
        """
        self._check(tag)
        if directed:
            return tuple(link.target for link in self._out[tag])
        return self._undirected[tag]

    def are_adjacent(self, a: str, b: str, *, directed: bool = False) -> bool:
        """True when one link joins ``a`` and ``b``.

        By default the direction is ignored, which is what comparing two successive views
        needs; ``directed=True`` asks for a link from ``a`` to ``b``. A place is not
        adjacent to itself.
        """
        self._check(b)
        return b in self.neighbours(a, directed=directed)

    def hops(self, a: str, b: str, *, max_hops: int | None = None, directed: bool = False) -> int | None:
        """The fewest links between ``a`` and ``b`` (breadth-first), ignoring steps.

        0 when ``a == b``; ``None`` when they are not connected, or are more than
        ``max_hops`` apart. Direction is ignored unless ``directed=True``.
        """
        self._check(a)
        self._check(b)
        if a == b:
            return 0
        if max_hops is not None and max_hops < 1:
            return None
        seen = {a}
        frontier: deque[tuple[str, int]] = deque([(a, 0)])
        while frontier:
            tag, depth = frontier.popleft()
            for near in self.neighbours(tag, directed=directed):
                if near == b:
                    return depth + 1
                if near not in seen and (max_hops is None or depth + 1 < max_hops):
                    seen.add(near)
                    frontier.append((near, depth + 1))
        return None
