"""Shortest routes over a ``BuildingGraph``, and finding the place a user asked for.

``shortest_route`` is Dijkstra with steps as weights. Among routes of equal steps it is
deterministic and independent of the order of the spec: it prefers fewer legs, then the
lexicographically smallest sequence of tags. Dijkstra over (steps, legs) finds each
place's best pair and keeps every link that reaches a place at its best; the best routes
to the target are exactly the paths over those links, all with the same number of legs,
so the smallest sequence of tags is the one that takes the smallest next tag at each
place. That is the minimum over all routes, in time O(E log V) and memory O(V + E): no
route is copied per place, which made a long corridor quadratic.

``resolve_destination`` turns what the user said or typed into a tag; see its docstring
for the matching rules.
"""

from __future__ import annotations

import difflib
import heapq
import re
import unicodedata
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from app.errors import InvalidInput, UnknownDestination
from app.navigation.graph import BuildingGraph, Link, Place

__all__ = ["Leg", "Route", "shortest_route", "resolve_tag", "resolve_destination"]

#: How many places an ambiguous or unknown destination lists at most.
MAX_CANDIDATES = 10
#: How many suggestions an unknown destination lists at most, and how alike they must be.
MAX_SUGGESTIONS = 5
SUGGESTION_CUTOFF = 0.7


@dataclass(frozen=True, slots=True)
class Leg:
    """One link of a route: from ``source`` to ``target``, ``steps`` long, by ``via``."""

    source: str
    target: str
    steps: int
    via: str = "walk"


@dataclass(frozen=True, slots=True)
class Route:
    """A route from ``source`` to ``target``; ``legs`` is empty when they are the same."""

    source: str
    target: str
    total_steps: int
    legs: tuple[Leg, ...]

    @property
    def tags(self) -> tuple[str, ...]:
        """The places passed, ``source`` first and ``target`` last."""
        return (self.source, *(leg.target for leg in self.legs))


def shortest_route(graph: BuildingGraph, source_tag: str, target_tag: str) -> Route:
    """The route with the fewest steps from ``source_tag`` to ``target_tag``.

    Ties go to fewer legs, then to the smallest sequence of tags. ``NotFound`` for an
    unknown tag; ``InvalidInput`` when no route exists.
    """
    graph.place(source_tag)
    graph.place(target_tag)
    if source_tag == target_tag:
        return Route(source_tag, target_tag, 0, ())

    # Heap entries are (steps, legs, tag); the tag only makes the pops deterministic.
    heap: list[tuple[int, int, str]] = [(0, 0, source_tag)]
    done: set[str] = set()
    best: dict[str, tuple[int, int]] = {source_tag: (0, 0)}
    # Every link reaching a place at its best (steps, legs): complete once the place is
    # done, as each such link leaves a place with a smaller best, done before it.
    best_in: dict[str, list[Link]] = {source_tag: []}
    while heap:
        steps, n_legs, tag = heapq.heappop(heap)
        if tag in done:
            continue
        done.add(tag)
        if tag == target_tag:
            legs = _smallest_best_route(best_in, source_tag, target_tag)
            return Route(source_tag, target_tag, steps, legs)
        for link in graph.links(tag):
            if link.target in done:
                continue
            candidate = (steps + link.steps, n_legs + 1)
            known = best.get(link.target)
            if known is None or candidate < known:
                best[link.target] = candidate
                best_in[link.target] = [link]
                heapq.heappush(heap, (*candidate, link.target))
            elif candidate == known:
                best_in[link.target].append(link)

    raise InvalidInput(
        f"no route from {graph.place(source_tag).name} ({source_tag!r}) to {graph.place(target_tag).name} "
        f"({target_tag!r}): the two places are not connected",
        extra={"from": source_tag, "to": target_tag},
    )


def _smallest_best_route(best_in: dict[str, list[Link]], source_tag: str, target_tag: str) -> tuple[Leg, ...]:
    """The legs of the best route with the smallest sequence of tags, from the links that
    reach each place at its best (see ``shortest_route``)."""
    # The links of some best route to the target, found walking back from it.
    onward: dict[str, list[Link]] = {}
    seen = {target_tag}
    stack = [target_tag]
    while stack:
        for link in best_in[stack.pop()]:
            onward.setdefault(link.source, []).append(link)
            if link.source not in seen:
                seen.add(link.source)
                stack.append(link.source)
    # All of those routes have the same number of legs, so the smallest sequence of tags
    # is the one taking the smallest next tag at each place.
    legs: list[Leg] = []
    tag = source_tag
    while tag != target_tag:
        link = min(onward[tag], key=lambda near: near.target)
        legs.append(Leg(link.source, link.target, link.steps, link.via))
        tag = link.target
    return tuple(legs)


_WORD = re.compile(r"[^\W_]+")


def _fold(text: str) -> str:
    """``text`` for caseless matching. NFKC first: a decomposed "Café" (e + combining
    accent), as some keyboards and files give it, or a fullwidth "ＣＡＦＥ" is the same text
    as the composed, plain one, which casefold alone does not see."""
    return unicodedata.normalize("NFKC", text).casefold()


def _normalise(text: str) -> str:
    return " ".join(_fold(text).split())


def _words(text: str) -> list[str]:
    return _WORD.findall(_fold(text))


def _word_prefix_match(query: list[str], words: list[str]) -> bool:
    """True when the query words are prefixes of a consecutive run of ``words``."""
    n = len(query)
    return any(all(words[start + k].startswith(query[k]) for k in range(n)) for start in range(len(words) - n + 1))


def _similarity(matchers: list[difflib.SequenceMatcher], n_words: int, place: Place) -> float:
    """How alike the query is to the place's tag, name, or a run of ``n_words`` of their
    words: the best ``ratio()`` of ``matchers`` (whose second sequence is the query, or its
    words joined). Exact when at least ``SUGGESTION_CUTOFF``; below it, only some score
    below it, as no more is needed and ``ratio()`` is costly (2.4 s for 2,000 places)."""
    texts = {_fold(place.tag), _fold(place.name)}
    for source in (place.tag, place.name):
        words = _words(source)
        starts = range(max(len(words) - n_words + 1, 1))
        texts.update(" ".join(words[i : i + n_words]) for i in starts)
    best = 0.0
    for matcher in matchers:
        for text in texts:
            matcher.set_seq1(text)
            # Both quick ratios bound ratio() from above: skip what cannot reach the cutoff.
            if matcher.real_quick_ratio() >= SUGGESTION_CUTOFF and matcher.quick_ratio() >= SUGGESTION_CUTOFF:
                best = max(best, matcher.ratio())
    return best


def _natural(tag: str) -> list[tuple[int, int | str]]:
    """Sort key reading digit runs as numbers, so 'floor3/x' comes before 'floor10/x'."""
    parts = (part for part in re.split(r"(\d+)", tag) if part)
    # isdecimal, not isdigit: "²" is a digit that int() refuses, and \d does not split off.
    return [(0, int(part)) if part.isdecimal() else (1, part) for part in parts]


def _listing(places: Iterable[Place]) -> list[dict[str, str]]:
    return [{"tag": place.tag, "name": place.name} for place in places]


def resolve_tag(graph: BuildingGraph, tag: str) -> str | None:
    """The graph's tag equal to ``tag``, with its case, or failing that the one equal to it
    in Unicode NFKC form (decomposed accents, fullwidth letters); None otherwise."""
    if tag in graph:
        return tag
    composed = unicodedata.normalize("NFKC", tag)
    same = [t for t in graph.tags if unicodedata.normalize("NFKC", t) == composed]
    return same[0] if len(same) == 1 else None


def resolve_destination(graph: BuildingGraph, query: str) -> str:
    """The tag of the one place ``query`` names, matched case-insensitively.

    Tried in order, stopping at the first rule that matches anything:

    1. the exact tag, with its case (a tag is an identifier and always wins), or failing
       that the one tag equal to it in Unicode NFKC form;
    2. a tag or a name equal to the query, ignoring case and repeated spaces;
    3. a tag or a name that starts with the query ("floor10/hall", "Floor 10 cl");
    4. word prefixes: the query's words start a consecutive run of the words of a tag or
       name, words being runs of letters and digits ("post off" finds
       "Basement 4 post office", "10 class" finds "Floor 10 classroom").

    One place found wins. Several raise ``UnknownDestination`` ("'x' matches 3 places")
    with ``extra={"candidates": [{tag, name}, ...]}`` in tag order (digits as numbers), at most
    ``MAX_CANDIDATES``. None raise ``UnknownDestination`` ("no place matches 'x'") whose
    candidates are the places most alike by ``difflib`` (possibly none). Misspellings are
    only ever suggested, never taken.
    """
    same = resolve_tag(graph, query)
    if same is not None:
        return same
    wanted = _normalise(query)
    if not wanted:
        raise UnknownDestination("the destination is empty", extra={"candidates": []})
    places = graph.places
    query_words = _words(wanted)
    rules: tuple[Callable[[str], bool], ...] = (
        lambda text: _normalise(text) == wanted,
        lambda text: _normalise(text).startswith(wanted),
        lambda text: bool(query_words) and _word_prefix_match(query_words, _words(text)),
    )
    for rule in rules:
        found = [place for place in places if rule(place.tag) or rule(place.name)]
        if len(found) == 1:
            return found[0].tag
        if found:
            found.sort(key=lambda p: _natural(p.tag))
            raise UnknownDestination(
                f"{query!r} matches {len(found)} places",
                extra={"candidates": _listing(found[:MAX_CANDIDATES])},
            )

    # One matcher per form of the query: SequenceMatcher indexes its second sequence once.
    matchers = [difflib.SequenceMatcher(None, "", q) for q in (wanted, " ".join(query_words))]
    n_words = max(len(query_words), 1)
    scored = sorted(
        ((_similarity(matchers, n_words, place), place) for place in places),
        key=lambda pair: (-pair[0], _natural(pair[1].tag)),
    )
    close = [place for score, place in scored if score >= SUGGESTION_CUTOFF][:MAX_SUGGESTIONS]
    raise UnknownDestination(f"no place matches {query!r}", extra={"candidates": _listing(close)})
