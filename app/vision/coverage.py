"""How well a trained map covers each place: the mapper's report before blind users rely on it.

Per place: how many images, from how many walks, how many features per image, and how
*distinctive* it is. Distinctiveness is leave-one-out self-localization: up to
``CoverageConfig.per_place`` of the place's mapped images each play a query, built from the
words, descriptors and keypoints the map already stores, with the image and its walk
neighbours (``neighbour_frames`` either side) hidden, as for a new photo taken a few steps
away. The share answered with the right place is the place's self-localization rate; the
places answered instead are its confusions.

Places below the thresholds get flags in plain words, e.g.
``"basement3/lefteatspace_east has 1 image; add at least 4"`` or
``"floor10/hallway is confused with floor11/hallway in 30% of cases"``.

Arrays (a ``MapIndex``) in, dataclasses out; no database, no HTTP.
"""

from __future__ import annotations

import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from app.vision.calibration import neighbourhood, stored_query
from app.vision.graph_test import Adjacency
from app.vision.localizer import LocalizerConfig, localize_view
from app.vision.map_index import MapIndex

__all__ = ["CoverageConfig", "Confusion", "PlaceCoverage", "CoverageReport", "place_coverage", "sample_rows"]


@dataclass(frozen=True)
class CoverageConfig:
    """Sampling and flag thresholds.

    - ``per_place``: at most this many images of a place are asked (work cap);
    - ``max_samples``: at most this many in all; places then get an equal share, at least
      ``min_per_place`` each;
    - ``min_images``: a place with fewer images is flagged ("add at least N");
    - ``min_self_localization``: a place whose rate is lower is flagged;
    - ``confusion_share``: a confusion with another place at least this often (and at least
      ``min_confusions`` times, so that one stray answer is not a flag) is flagged;
    - ``tests``: the single-view tests of the run (the serving default).
    """

    per_place: int = 20
    max_samples: int = 300
    min_per_place: int = 5
    neighbour_frames: int = 2
    min_images: int = 5
    min_features: int = 100
    min_self_localization: float = 0.7
    confusion_share: float = 0.2
    min_confusions: int = 2
    tests: tuple[str, ...] = ("homography", "query_expansion", "graph")
    seed: int = 0
    workers: int = 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Confusion:
    tag: str
    count: int
    share: float


@dataclass
class PlaceCoverage:
    """One place. ``self_localization`` is ``None`` when no image could be asked (no image,
    or every other image of the place is a hidden walk neighbour)."""

    tag: str
    images: int
    walks: int
    mean_features: float
    sampled: int
    self_localization: float | None
    not_found: int = 0
    confused_with: list[Confusion] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)

    @property
    def flagged(self) -> bool:
        return bool(self.flags)


@dataclass
class CoverageReport:
    places: list[PlaceCoverage]
    config: CoverageConfig
    sampled: int
    seconds: float

    @property
    def flags(self) -> list[str]:
        return [flag for place in self.places for flag in place.flags]

    @property
    def self_localization(self) -> float | None:
        """Over every sampled image (a building-wide figure)."""
        asked = sum(p.sampled for p in self.places if p.self_localization is not None)
        if not asked:
            return None
        right = sum(p.self_localization * p.sampled for p in self.places if p.self_localization is not None)
        return right / asked

    def to_dict(self) -> dict[str, Any]:
        return {
            "places": [
                {
                    **{k: v for k, v in asdict(p).items() if k != "confused_with"},
                    "confused_with": [asdict(c) for c in p.confused_with],
                    "flagged": p.flagged,
                }
                for p in self.places
            ],
            "flags": self.flags,
            "flagged_places": sum(1 for p in self.places if p.flagged),
            "self_localization": self.self_localization,
            "sampled": self.sampled,
            "seconds": round(self.seconds, 3),
            "config": self.config.to_dict(),
        }


def sample_rows(index: MapIndex, config: CoverageConfig) -> dict[str, list[int]]:
    """Rows to ask per tag: seeded, without replacement, capped as ``config`` says."""
    by_tag: dict[str, list[int]] = defaultdict(list)
    for row, tag in enumerate(index.tags):
        by_tag[tag].append(row)
    if not by_tag:
        return {}
    share = max(config.min_per_place, config.max_samples // len(by_tag))
    take = min(config.per_place, share)
    rng = np.random.default_rng(config.seed)
    return {
        tag: sorted(int(r) for r in (rng.choice(rows, size=take, replace=False) if len(rows) > take else rows))
        for tag, rows in sorted(by_tag.items())
    }


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def place_coverage(
    index: MapIndex,
    adjacent: Adjacency | None = None,
    localizer_config: LocalizerConfig = LocalizerConfig(),
    config: CoverageConfig = CoverageConfig(),
    all_tags: Iterable[str] = (),
    progress: Callable[[float], None] | None = None,
) -> CoverageReport:
    """The coverage of every place of ``index`` (plus ``all_tags`` with no image at all),
    sorted with the flagged places first, then by tag."""
    started = time.perf_counter()
    rows_of: dict[str, list[int]] = defaultdict(list)
    for row, tag in enumerate(index.tags):
        rows_of[tag].append(row)
    samples = sample_rows(index, config)
    jobs = [(tag, row) for tag, rows in samples.items() for row in rows]

    def ask(job: tuple[str, int]) -> tuple[str, str | None, bool]:
        tag, row = job
        hidden = neighbourhood(index, row, config.neighbour_frames)
        if all(r in hidden for r in rows_of[tag]):
            return tag, None, False  # nothing of this place left to find
        query = stored_query(index, row)
        result = localize_view(index, query, config.tests, localizer_config, adjacent, hidden)
        return tag, result.tag, True

    outcomes: dict[str, list[str | None]] = defaultdict(list)
    done = 0
    with ThreadPoolExecutor(max_workers=max(1, config.workers)) as pool:
        for tag, answered, asked in pool.map(ask, jobs):
            done += 1
            if asked:
                outcomes[tag].append(answered)
            if progress and done % 20 == 0:
                progress(done / max(len(jobs), 1))

    places: list[PlaceCoverage] = []
    for tag in sorted(set(rows_of) | set(all_tags)):
        rows = rows_of.get(tag, [])
        answers = outcomes.get(tag, [])
        walks = len({index.walks[r] for r in rows if index.walks[r] is not None})
        mean_features = float(np.mean([index.keypoints[r].shape[0] for r in rows])) if rows else 0.0
        wrong = Counter(a for a in answers if a is not None and a != tag)
        place = PlaceCoverage(
            tag=tag,
            images=len(rows),
            walks=walks,
            mean_features=round(mean_features, 1),
            sampled=len(answers),
            self_localization=(sum(a == tag for a in answers) / len(answers)) if answers else None,
            not_found=sum(a is None for a in answers),
            confused_with=[
                Confusion(t, n, n / len(answers))
                for t, n in sorted(wrong.items(), key=lambda item: (-item[1], item[0]))[:5]
            ],
        )
        place.flags = _flags(place, config)
        places.append(place)
    places.sort(key=lambda p: (not p.flagged, p.tag))
    return CoverageReport(places, config, sum(p.sampled for p in places), time.perf_counter() - started)


def _flags(place: PlaceCoverage, config: CoverageConfig) -> list[str]:
    flags: list[str] = []
    if place.images < config.min_images:
        flags.append(
            f"{place.tag} has {_plural(place.images, 'image')}; add at least {config.min_images - place.images}"
        )
    if place.images and place.mean_features < config.min_features:
        flags.append(
            f"{place.tag} images have {place.mean_features:.0f} features on average "
            f"(under {config.min_features}); photograph more textured views"
        )
    if place.self_localization is not None and place.self_localization < config.min_self_localization:
        flags.append(
            f"{place.tag} finds itself in only {100 * place.self_localization:.0f}% of cases; "
            f"add photos from more positions"
        )
    for confusion in place.confused_with:
        if confusion.share >= config.confusion_share and confusion.count >= config.min_confusions:
            flags.append(f"{place.tag} is confused with {confusion.tag} in {100 * confusion.share:.0f}% of cases")
    return flags
