"""The serving indexes: one trained ``MapIndex`` per building, held in memory.

``IndexRegistry`` is created in the lifespan, filled by ``load_all`` from the
database, swapped atomically when training succeeds, and (with a session factory)
kept in step with the database: lazy loading, newer versions stored by another
process, and a bound on how many indexes stay in memory. A building whose stored
index cannot be loaded is marked unavailable with the reason; the others keep
serving. Every method is thread-safe.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.db import read_large_binary
from app.errors import IndexUnavailable, NotTrained
from app.models import Building, Image, ImageFeatures, MapIndexRecord, Vocabulary, utcnow
from app.vision import features
from app.vision.map_index import MapIndex

__all__ = ["ServingIndex", "IndexRegistry", "load_serving_index"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServingIndex:
    """The index a building localizes against. ``trained_at`` is the record's creation time.
    ``dropped_images``: ids of the stored index's images that were deleted before it was
    loaded, left out in memory (an incremental training stores the index without them)."""

    building_id: int
    version: int
    index_id: int
    map_index: MapIndex
    loaded_at: datetime
    trained_at: datetime | None = None
    dropped_images: tuple[int, ...] = ()


def load_serving_index(session: Session, building_id: int, index_id: int) -> ServingIndex:
    """Rebuild the stored index ``index_id`` from its vocabulary and blob (and, for a
    format-1 blob, the images' features).

    Images deleted since the index was stored (deletion is allowed while an index
    serves) are dropped in memory, as an incremental update would drop them, and
    listed in ``dropped_images``. Raises ``ValueError``/``LookupError`` when anything
    else is missing or damaged.
    """
    record = session.get(MapIndexRecord, index_id)
    if record is None or record.building_id != building_id:
        raise LookupError(f"index {index_id} does not exist")
    vocabulary = session.get(Vocabulary, record.vocabulary_id)
    if vocabulary is None:
        raise LookupError(f"vocabulary {record.vocabulary_id} of index {index_id} does not exist")
    centroids = MapIndex.centroids_from_bytes(vocabulary.centroids)
    blob = read_large_binary(session, select(MapIndexRecord.blob).where(MapIndexRecord.id == index_id)) or b""
    if MapIndex.carries_matching(blob):
        present = set(session.scalars(select(Image.id).where(Image.building_id == building_id)))
        map_index_args: dict = {"present": present}
    else:
        # A format-1 index, stored without keypoints and match codes: rebuild them from the features.
        rows = session.execute(
            select(ImageFeatures.image_id, ImageFeatures.keypoints, ImageFeatures.descriptors)
            .join(Image, Image.id == ImageFeatures.image_id)
            .where(Image.building_id == building_id)
        )
        images = {image_id: features.from_blobs(kp, desc) for image_id, kp, desc in rows}
        present = set(images)
        map_index_args = {"images": images}
    dropped = tuple(int(i) for i in MapIndex.stored_image_ids(blob) if int(i) not in present)
    map_index = MapIndex.from_bytes(blob, centroids, drop_missing=True, **map_index_args)
    if dropped:
        log.info("building %s: index %s loaded without %d deleted images", building_id, index_id, len(dropped))
    return ServingIndex(
        building_id=building_id,
        version=record.version,
        index_id=record.id,
        map_index=map_index,
        loaded_at=utcnow(),
        trained_at=record.created_at,
        dropped_images=dropped,
    )


class IndexRegistry:
    """Per building: a ``ServingIndex``, or the reason the stored one is unavailable.

    With a ``session_factory`` the registry also follows the database, so several
    processes (API replicas, a CLI training next to a server) share one truth:

    - a building's index is loaded on first use (``get``) if it was not at start-up;
    - every ``poll_s`` seconds per building, ``get`` checks the building's serving
      index in the database and loads a newer version when there is one; it never
      goes back to an older version than the one it has served;
    - with ``max_loaded`` > 0 at most that many indexes stay in memory, the least
      recently used are evicted (and loaded again on their next use).

    With ``query_graph`` every index that starts serving (loaded, refreshed, trained,
    imported) first builds its vocabulary's HNSW graph for photos
    (``vocabulary.Quantizer.build_graph``), so the first photo after a load or a training
    does not wait for it.
    """

    def __init__(self, session_factory: sessionmaker[Session] | None = None, max_loaded: int = 0,
                 poll_s: float = 2.0, clock: Callable[[], float] = time.monotonic,
                 query_graph: bool = False) -> None:
        self._lock = threading.Lock()
        self._serving: OrderedDict[int, ServingIndex] = OrderedDict()
        self._unavailable: dict[int, str] = {}
        self._session_factory = session_factory
        self._max_loaded = max_loaded
        self._poll_s = poll_s
        self._clock = clock
        self._checked: dict[int, float] = {}
        self._failed: dict[int, int] = {}  # building -> index id that could not be loaded
        self._loading: dict[int, threading.Lock] = {}
        self._query_graph = query_graph

    def load_all(self, session_factory: sessionmaker[Session]) -> None:
        """Load the buildings' serving indexes (the ``max_loaded`` most recently stored
        ones when bounded); a failure marks only that building."""
        with session_factory() as session:
            query = (select(Building.id, Building.serving_index_id).where(Building.serving_index_id.is_not(None))
                     .order_by(Building.serving_index_id.desc()))
            if self._max_loaded > 0:
                query = query.limit(self._max_loaded)
            for building_id, index_id in session.execute(query).all():
                self._load(session, building_id, index_id)

    def _load(self, session: Session, building_id: int, index_id: int) -> ServingIndex | None:
        try:
            serving = load_serving_index(session, building_id, index_id)
        except Exception as exc:  # one damaged index must not stop the others
            reason = f"stored index {index_id} could not be loaded: {exc}"
            log.warning("building %s: %s", building_id, reason)
            with self._lock:
                self._failed[building_id] = index_id
                if building_id not in self._serving:
                    self._unavailable[building_id] = reason
            return None
        self.swap(building_id, serving)
        log.info("building %s: serving index version %s", building_id, serving.version)
        return serving

    def get(self, building_id: int) -> ServingIndex:
        """The serving index (loaded or refreshed from the database when due), or
        ``NotTrained`` / ``IndexUnavailable``."""
        if self._session_factory is not None:
            self._refresh(building_id)
        with self._lock:
            serving = self._serving.get(building_id)
            if serving is not None:
                self._serving.move_to_end(building_id)
            reason = self._unavailable.get(building_id)
        if serving is not None:
            return serving
        if reason is not None:
            raise IndexUnavailable(f"building {building_id}: {reason}")
        raise NotTrained(f"building {building_id} has no trained index yet; POST /v1/buildings/{building_id}/train")

    def _refresh(self, building_id: int) -> None:
        """Load the building's stored serving index if it is not loaded, or newer."""
        now = self._clock()
        with self._lock:
            loaded = building_id in self._serving
            last = self._checked.get(building_id)
            if loaded and last is not None and now - last < self._poll_s:
                return
            self._checked[building_id] = now
            guard = self._loading.setdefault(building_id, threading.Lock())
        with guard, self._session_factory() as session:
            row = session.execute(
                select(Building.serving_index_id, MapIndexRecord.version)
                .join(MapIndexRecord, MapIndexRecord.id == Building.serving_index_id)
                .where(Building.id == building_id)
            ).first()
            if row is None:
                return
            index_id, version = row
            with self._lock:
                current = self._serving.get(building_id)
                failed = self._failed.get(building_id)
            if current is not None and (current.index_id == index_id or current.version >= version):
                return
            if failed == index_id:
                return  # the same damaged index: it stays unavailable until a new one is stored
            self._load(session, building_id, index_id)

    def unavailable_ids(self) -> list[int]:
        """Buildings whose stored index could not be loaded, in id order."""
        with self._lock:
            return sorted(self._unavailable)

    def peek(self, building_id: int) -> tuple[ServingIndex | None, str | None]:
        """(serving index or None, unavailable reason or None), without raising or loading."""
        with self._lock:
            return self._serving.get(building_id), self._unavailable.get(building_id)

    def swap(self, building_id: int, serving: ServingIndex) -> None:
        """Serve ``serving`` from now on, unless a newer version already serves."""
        if self._query_graph:
            serving.map_index.quantizer.build_graph()  # outside the lock: it takes a moment
        with self._lock:
            current = self._serving.get(building_id)
            if current is not None and current.version > serving.version:
                log.warning("building %s: not going back from version %s to %s", building_id, current.version,
                            serving.version)
                return
            self._serving[building_id] = serving
            self._serving.move_to_end(building_id)
            self._unavailable.pop(building_id, None)
            self._failed.pop(building_id, None)
            while self._max_loaded > 0 and len(self._serving) > self._max_loaded:
                evicted, _ = self._serving.popitem(last=False)
                self._checked.pop(evicted, None)
                log.info("building %s: index evicted (WAYFINDER_MAX_LOADED_INDEXES=%s)", evicted, self._max_loaded)

    def loaded_ids(self) -> list[int]:
        """Buildings with an index in memory, least recently used first."""
        with self._lock:
            return list(self._serving)

    def mark_unavailable(self, building_id: int, reason: str) -> None:
        with self._lock:
            self._serving.pop(building_id, None)
            self._unavailable[building_id] = reason

    def drop(self, building_id: int) -> None:
        with self._lock:
            self._serving.pop(building_id, None)
            self._unavailable.pop(building_id, None)
            self._checked.pop(building_id, None)
            self._failed.pop(building_id, None)
