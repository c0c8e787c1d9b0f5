"""Navigation: the building graph, Dijkstra over steps, and spoken directions.

A pure library (no database, no HTTP): ``graph`` holds and validates the places and
links, ``routing`` finds the shortest route and resolves a place the user named,
``instructions`` turns a route into sentences for text-to-speech. Errors are the domain
errors of ``app.errors``.
"""

from app.navigation.graph import BuildingGraph, Link, Place, validate_graph_spec
from app.navigation.instructions import spoken_instructions
from app.navigation.routing import Leg, Route, resolve_place, shortest_route

__all__ = [
    "BuildingGraph",
    "Place",
    "Link",
    "validate_graph_spec",
    "Leg",
    "Route",
    "shortest_route",
    "resolve_place",
    "spoken_instructions",
]
