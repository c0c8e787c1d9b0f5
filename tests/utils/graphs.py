"""Graph documents for tests and benches."""

from __future__ import annotations

import random

from app.navigation.graph import MAX_EDGES, MAX_NODES

__all__ = ["largest_graph"]


def largest_graph(seed: int) -> dict:
    """A connected graph document of MAX_NODES nodes and MAX_EDGES edges (a chain plus
    random pairs), as ``PUT /graph`` takes it; ``seed`` varies the names and steps."""
    rng = random.Random(seed)
    nodes = [{"tag": f"n{i}", "name": f"Room {i} ({seed})", "floor": i % 7} for i in range(MAX_NODES)]
    pairs = {(i, i + 1) for i in range(MAX_NODES - 1)}
    while len(pairs) < MAX_EDGES:
        a, b = rng.randrange(MAX_NODES), rng.randrange(MAX_NODES)
        if a < b:
            pairs.add((a, b))
    edges = [{"from": f"n{a}", "to": f"n{b}", "steps": rng.randint(1, 60)} for a, b in sorted(pairs)]
    return {"nodes": nodes, "edges": edges}
