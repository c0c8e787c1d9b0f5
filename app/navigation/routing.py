"""Shortest routes over a ``BuildingGraph``, and finding the place a user asked for.

``shortest_route`` is Dijkstra with steps as weights. Among routes of equal steps it is
deterministic and independent of the order of the spec: it prefers fewer legs, then the
lexicographically smallest sequence of tags. Dijkstra over (steps, legs) finds each
place's best pair and keeps every link that reaches a place at its best; the best routes
to the target are exactly the paths over those links, all with the same number of legs,
so the smallest sequence of tags is the one that takes the smallest next tag at each
place. That is the minimum over all routes, in time O(E log V) and memory O(V + E): no
route is copied per place, which made a long corridor quadratic.

``resolve_place`` turns what the user said or typed into a tag; see its docstring
for the matching rules.
"""

from __future__ import annotations

import difflib
import heapq
import re
import unicodedata
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import partial

from app.errors import InvalidInput, UnknownDestination, UnknownPlace
from app.navigation.graph import BuildingGraph, Link, Place

__all__ = ["Leg", "Route", "shortest_route", "resolve_tag", "resolve_place"]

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
    """``text`` for case- and accent-insensitive matching: "Café", "CAFE", a decomposed
    "Cafe\u0301" (as some keyboards and files give it) and a fullwidth "ＣＡＦＥ" all fold to
    "cafe". NFKD splits the accents off and the fullwidth forms down, casefold makes "ß" "ss"."""
    if text.isascii():
        return text.lower()  # the same for ASCII, and most tags and names are
    decomposed = unicodedata.normalize("NFKD", text)
    bare = "".join(c for c in decomposed if not unicodedata.combining(c))
    return unicodedata.normalize("NFC", bare.casefold())


def _normalise(text: str) -> str:
    return " ".join(_fold(text).split())


def _words(text: str) -> list[str]:
    return _WORD.findall(_fold(text))


def _run_match(query: Sequence[Callable[[str], bool]], words: list[str]) -> bool:
    """True when each of ``query``'s tests accepts one word of a consecutive run of ``words``."""
    n = len(query)
    return any(all(query[k](words[start + k]) for k in range(n)) for start in range(len(words) - n + 1))


def _word_prefix_match(query: list[str], words: list[str]) -> bool:
    """True when the query words are prefixes of a consecutive run of ``words``."""
    return _run_match([partial(_starts_with, q) for q in query], words)


def _starts_with(prefix: str, word: str) -> bool:
    return word.startswith(prefix)


def max_typos(a: str, b: str) -> int:
    """How many edits may turn word ``a`` into word ``b`` for them to be taken as the same:
    0 for a word with a digit (floor 1 is not floor 2) or under 4 letters, 1 up to 7 letters,
    2 from 8, counted on the shorter word."""
    if not (a.isalpha() and b.isalpha()):
        return 0
    shorter = min(len(a), len(b))
    return 0 if shorter < 4 else 1 if shorter < 8 else 2


def edit_distance(a: str, b: str, bound: int) -> int:
    """Damerau-Levenshtein distance (optimal string alignment: insertions, deletions,
    substitutions and swaps of two neighbours), or ``bound + 1`` once it must exceed ``bound``."""
    if a == b:
        return 0
    if bound == 0 or abs(len(a) - len(b)) > bound:
        return bound + 1
    before: list[int] = []
    row = list(range(len(b) + 1))
    for i in range(1, len(a) + 1):
        earlier, before, row = before, row, [i] + [0] * len(b)
        for j in range(1, len(b) + 1):
            cost = a[i - 1] != b[j - 1]
            row[j] = min(before[j] + 1, row[j - 1] + 1, before[j - 1] + cost)
            if i > 1 and j > 1 and a[i - 1] == b[j - 2] and a[i - 2] == b[j - 1]:
                row[j] = min(row[j], earlier[j - 2] + 1)
        if min(row) > bound:
            return bound + 1
    return row[-1]


def _close_words(query: list[str], vocabulary: set[str]) -> list[set[str]]:
    """For each query word, the words of ``vocabulary`` (the building's distinct words: it
    repeats them across places) that it starts or is within ``max_typos`` of."""
    return [
        {w for w in vocabulary if w.startswith(q) or edit_distance(q, w, max_typos(q, w)) <= max_typos(q, w)}
        for q in query
    ]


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


def resolve_place(graph: BuildingGraph, query: str, *, role: str = "destination") -> str:
    """The tag of the one place ``query`` names, matched ignoring case and accents.

    Tried in order, stopping at the first rule that matches anything, so an exact match
    always beats a looser one:

    1. the exact tag, with its case (a tag is an identifier and always wins), or failing
       that the one tag equal to it in Unicode NFKC form;
    2. a tag or a name equal to the query, ignoring case, accents and repeated spaces;
    3. a tag or a name that starts with the query ("floor10/hall", "Floor 10 cl");
    4. word prefixes: the query's words start a consecutive run of the words of a tag or
       name, words being runs of letters and digits ("post off" finds
       "Basement 4 post office", "10 class" finds "Floor 10 classroom");
    5. misspelt words: as 4, a word also matching a word within ``max_typos`` edits of it
       ("cafeteria" finds "Basement 4 cateferia belowview", "post ofice" the post office).

    One place found wins. Several raise ``UnknownPlace`` ("'x' matches 3 places") with
    ``extra={"candidates": [{tag, name}, ...]}`` in tag order (digits as numbers), at most
    ``MAX_CANDIDATES``. None raise it ("no place matches 'x'") with the places most alike by
    ``difflib`` as candidates (possibly none). ``role`` is "destination" (raising
    ``UnknownDestination``) or "start" (raising ``UnknownPlace``, its detail saying so).
    """
    error, said = (UnknownDestination, "") if role == "destination" else (UnknownPlace, f"{role}: ")
    same = resolve_tag(graph, query)
    if same is not None:
        return same
    wanted = _normalise(query)
    if not wanted:
        raise error(f"the {role} is empty", extra={"candidates": []})
    places = graph.places
    query_words = _words(wanted)
    # Each place's tag and name, folded once; their words only when a rule needs them.
    forms = [(place, (_normalise(place.tag), _normalise(place.name))) for place in places]
    words_of: dict[str, list[str]] = {}

    def words(text: str) -> list[str]:
        if text not in words_of:
            words_of[text] = _WORD.findall(text)
        return words_of[text]

    def rules() -> Iterator[Callable[[str], bool]]:
        yield lambda text: text == wanted
        yield lambda text: text.startswith(wanted)
        if query_words:
            yield lambda text: _word_prefix_match(query_words, words(text))
            # Only when the rules before found nothing: it compares every word of the building.
            vocabulary = {word for _, texts in forms for text in texts for word in words(text)}
            close = [near.__contains__ for near in _close_words(query_words, vocabulary)]
            yield lambda text: _run_match(close, words(text))

    for rule in rules():
        found = [place for place, texts in forms if any(rule(text) for text in texts)]
        if len(found) == 1:
            return found[0].tag
        if found:
            found.sort(key=lambda p: _natural(p.tag))
            raise error(
                f"{said}{query!r} matches {len(found)} places",
                extra={"candidates": _listing(found[:MAX_CANDIDATES])},
            )

    # One matcher per form of the query: SequenceMatcher indexes its second sequence once.
    matchers = [difflib.SequenceMatcher(None, "", q) for q in (wanted, " ".join(query_words))]
    n_words = max(len(query_words), 1)
    scored = sorted(
        ((_similarity(matchers, n_words, place), place) for place in places),
        key=lambda pair: (-pair[0], _natural(pair[1].tag)),
    )
    suggested = [place for score, place in scored if score >= SUGGESTION_CUTOFF][:MAX_SUGGESTIONS]
    raise error(f"{said}no place matches {query!r}", extra={"candidates": _listing(suggested)})
