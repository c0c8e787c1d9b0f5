"""Spoken directions: a ``Route`` turned into short sentences for text-to-speech.

One sentence per walk leg, one per run of consecutive elevator (or stairs) legs that keep
going the same way (up, or down), and an arrival sentence at the end. An elevator leg's
steps are its cost for the route (the wait and the ride, counted in steps, so a route's
``total_steps`` includes them) and are not spoken::

    Walk about 9 steps to Floor 8 elevator.
    Take the elevator up 2 floors to Floor 10 elevator.
    Turn left, then walk about 8 steps to Cafeteria.
    Take the stairs down 1 floor to Floor 3 stairs, about 22 steps.
    You have arrived at Cafeteria.

Places are spoken by name. Floors up or down come from the places' ``floor`` numbers;
when either is unknown (or equal) the sentence just says where to ("Take the elevator to
Floor 12 elevator.").

Turns. Coordinates are planar with x to the east and y to the north (counter-clockwise
positive, as in mathematics). At a junction, a place between two walk legs, the signed
angle from the incoming direction ``d_in`` to the outgoing ``d_out`` is
``atan2(cross, dot)`` with ``cross = d_in.x * d_out.y - d_in.y * d_out.x``; a positive
angle is a left turn. Under 30 degrees either way is "Continue straight on", over 150 is
"Turn around", anything else "Turn left" / "Turn right". There is no turn phrase on the
first leg or after an elevator or stairs (the user's heading is unknown), nor when any
of the three places lacks coordinates or two of them coincide, nor when the coordinates
overflow the arithmetic (the graph validator bounds them, so only for hand-built places).
"""

from __future__ import annotations

import math

from app.navigation.graph import BuildingGraph, Place
from app.navigation.routing import Leg, Route

__all__ = ["STRAIGHT_DEGREES", "AROUND_DEGREES", "spoken_instructions", "turn_phrase"]

#: Below this absolute angle (degrees) a junction is "straight on".
STRAIGHT_DEGREES = 30.0
#: Above this absolute angle (degrees) a junction is "turn around".
AROUND_DEGREES = 150.0


def _plural(count: int, word: str) -> str:
    return f"{count} {word}" if count == 1 else f"{count} {word}s"


def turn_phrase(before: Place, junction: Place, after: Place) -> str | None:
    """ "Turn left", "Turn right", "Continue straight on", "Turn around", or ``None``.

    ``None`` when a place lacks coordinates, two consecutive places coincide, or the
    coordinates are too large to compute the angle. Conventions as in the module docstring.
    """
    b, j, a = before.position, junction.position, after.position
    if b is None or j is None or a is None:
        return None
    in_x, in_y = j[0] - b[0], j[1] - b[1]
    out_x, out_y = a[0] - j[0], a[1] - j[1]
    if (in_x == 0 and in_y == 0) or (out_x == 0 and out_y == 0):
        return None
    cross = in_x * out_y - in_y * out_x
    dot = in_x * out_x + in_y * out_y
    if not (math.isfinite(cross) and math.isfinite(dot)):
        # Coordinates so large the arithmetic overflowed: atan2 would give NaN (read as a
        # right turn) or a made-up 45 degrees. No turn rather than a wrong one.
        return None
    angle = math.degrees(math.atan2(cross, dot))
    if abs(angle) < STRAIGHT_DEGREES:
        return "Continue straight on"
    if abs(angle) > AROUND_DEGREES:
        return "Turn around"
    return "Turn left" if angle > 0 else "Turn right"


def _direction(graph: BuildingGraph, leg: Leg) -> int:
    """+1 up, -1 down, 0 level or unknown."""
    start, end = graph.place(leg.source).floor, graph.place(leg.target).floor
    return 0 if start is None or end is None else (end > start) - (end < start)


def _groups(graph: BuildingGraph, legs: tuple[Leg, ...]) -> list[list[Leg]]:
    """Walk legs alone; consecutive elevator legs together, and likewise stairs, while
    they keep going the same way. Up 30 floors to a sky lobby, then down 2 in another
    lift, spoken as one group, was "up 28 floors"."""
    groups: list[list[Leg]] = []
    heading = 0
    for leg in legs:
        direction = _direction(graph, leg)
        if groups and leg.via != "walk" and groups[-1][-1].via == leg.via and direction * heading >= 0:
            groups[-1].append(leg)
            heading = heading or direction
        else:
            groups.append([leg])
            heading = direction
    return groups


def _sentence(text: str) -> str:
    """``text`` with a full stop, unless a place name already ended it ("Exit!", "St.")."""
    return text if text.endswith((".", "!", "?")) else text + "."


def _floor_change(start: Place, end: Place) -> str:
    """ " up 2 floors" / " down 1 floor", or "" when unknown or level."""
    if start.floor is None or end.floor is None or start.floor == end.floor:
        return ""
    change = end.floor - start.floor
    direction = "up" if change > 0 else "down"
    return f" {direction} {_plural(abs(change), 'floor')}"


def spoken_instructions(graph: BuildingGraph, route: Route) -> list[str]:
    """The sentences to speak for ``route``, ending with the arrival sentence.

    A zero-length route gives only ``["You are already at <name>."]``.
    """
    if not route.legs:
        return [_sentence(f"You are already at {graph.place(route.source).name}")]

    sentences: list[str] = []
    previous: Leg | None = None
    for group in _groups(graph, route.legs):
        first, last = group[0], group[-1]
        start, end = graph.place(first.source), graph.place(last.target)
        if first.via == "walk":
            walk = _sentence(f"walk about {_plural(first.steps, 'step')} to {end.name}")
            turn = None
            if previous is not None and previous.via == "walk":
                turn = turn_phrase(graph.place(previous.source), start, end)
            sentences.append(f"{turn}, then {walk}" if turn else walk[0].upper() + walk[1:])
        elif first.via == "elevator":
            sentences.append(_sentence(f"Take the elevator{_floor_change(start, end)} to {end.name}"))
        else:
            steps = sum(leg.steps for leg in group)
            sentences.append(
                f"Take the {first.via}{_floor_change(start, end)} to {end.name}, about {_plural(steps, 'step')}."
            )
        previous = last
    sentences.append(_sentence(f"You have arrived at {graph.place(route.target).name}"))
    return sentences
