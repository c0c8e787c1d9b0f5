"""The serving indexes: one trained ``MapIndex`` per building, held in memory.

``IndexRegistry`` is created in the lifespan, filled by ``load_all`` from the
database, swapped atomically when training succeeds, and (with a session factory)
kept in step with the database: lazy loading, newer versions stored by another
process, and a bound on how many indexes stay in memory. A building whose stored
index cannot be loaded is marked unavailable with the reason; the others keep
serving. A database error while loading is not such a reason: the load is tried
again (at the next request, or the next poll when an older version serves). A
building deleted (here, or through another process sharing the database) is
forgotten for good: building ids are never given twice (migration 0005), so no late
load or training can put its index back. Every method is thread-safe.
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
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app.db import read_large_binary, storage_error
from app.errors import IndexUnavailable, NotFound, NotTrained, StorageUnavailable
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

    def __init__(
        self,
        session_factory: sessionmaker[Session] | None = None,
        max_loaded: int = 0,
        poll_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
        query_graph: bool = False,
    ) -> None:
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
        self._deleted: set[int] = set()
        self._query_graph = query_graph

    def load_all(self, session_factory: sessionmaker[Session]) -> None:
        """Load the buildings' serving indexes (the ``max_loaded`` most recently stored
        ones when bounded); a failure marks only that building."""
        with session_factory() as session:
            query = (
                select(Building.id, Building.serving_index_id)
                .where(Building.serving_index_id.is_not(None))
                .order_by(Building.serving_index_id.desc())
            )
            if self._max_loaded > 0:
                query = query.limit(self._max_loaded)
            for building_id, index_id in session.execute(query).all():
                assert index_id is not None  # the query keeps only buildings with an index
                try:
                    self._load(session, building_id, index_id)
                except StorageUnavailable:
                    pass  # logged; it loads on first use instead

    def _load(self, session: Session, building_id: int, index_id: int) -> ServingIndex | None:
        """Load and swap in the stored index; None when it is damaged (the building is then
        marked unavailable, unless another index serves). ``StorageUnavailable`` when the
        database failed meanwhile: nothing is marked, so the next attempt loads it again."""
        try:
            serving = load_serving_index(session, building_id, index_id)
        except SQLAlchemyError as exc:
            log.warning(
                "building %s: the database failed while loading index %s; it is tried again: %s",
                building_id,
                index_id,
                exc,
            )
            raise storage_error(exc) or StorageUnavailable(
                f"the database failed while loading building {building_id}'s index; retry"
            ) from exc
        except Exception as exc:  # one damaged index must not stop the others
            reason = f"stored index {index_id} could not be loaded: {exc}"
            log.warning("building %s: %s", building_id, reason)
            with self._lock:
                if building_id in self._deleted:
                    return None  # the index went with its building while it loaded
                self._failed[building_id] = index_id
                if building_id not in self._serving:
                    self._unavailable[building_id] = reason
            return None
        if not self.swap(building_id, serving):
            return None
        log.info("building %s: serving index version %s", building_id, serving.version)
        return serving

    def get(self, building_id: int) -> ServingIndex:
        """The serving index (loaded or refreshed from the database when due), or
        ``NotTrained`` / ``IndexUnavailable`` / ``NotFound`` (deleted); ``StorageUnavailable``
        when it had to be loaded and the database failed."""
        refreshed = self._refresh(building_id) if self._session_factory is not None else None
        with self._lock:
            serving = self._serving.get(building_id)
            if serving is not None:
                self._serving.move_to_end(building_id)
            elif building_id not in self._deleted:
                # Evicted by another building's load since the refresh: still this request's answer.
                serving = refreshed
            reason = self._unavailable.get(building_id)
        if serving is not None:
            return serving
        if building_id in self._deleted:
            raise NotFound(f"building {building_id} does not exist")
        if reason is not None:
            raise IndexUnavailable(f"building {building_id}: {reason}")
        raise NotTrained(f"building {building_id} has no trained index yet; POST /v1/buildings/{building_id}/train")

    def _refresh(self, building_id: int) -> ServingIndex | None:
        """Load the building's stored serving index if it is not loaded, or newer; answer
        the index that serves after it (None when none does)."""
        now = self._clock()
        with self._lock:
            if building_id in self._deleted:
                return None
            current = self._serving.get(building_id)
            last = self._checked.get(building_id)
            if current is not None and last is not None and now - last < self._poll_s:
                return current
            self._checked[building_id] = now
            guard = self._loading.setdefault(building_id, threading.Lock())
        assert self._session_factory is not None  # get() refreshes only with a session factory
        with guard, self._session_factory() as session:
            try:
                row = session.execute(
                    select(Building.id, Building.serving_index_id, MapIndexRecord.version)
                    .outerjoin(MapIndexRecord, MapIndexRecord.id == Building.serving_index_id)
                    .where(Building.id == building_id)
                ).first()
            except SQLAlchemyError as exc:
                if current is not None:
                    log.warning(
                        "building %s: the database failed while checking for a newer index: %s", building_id, exc
                    )
                    return current  # what it served a moment ago; checked again at the next poll
                raise storage_error(exc) or StorageUnavailable(
                    f"the database failed while looking up building {building_id}'s index; retry"
                ) from exc
            if row is None:
                self.forget(building_id)
                return None
            _, index_id, version = row
            with self._lock:
                current = self._serving.get(building_id)
                failed = self._failed.get(building_id)
            if index_id is None or version is None:
                return current
            if current is not None and (current.index_id == index_id or current.version >= version):
                return current
            if failed == index_id:
                return current  # the same damaged index: it stays unavailable until a new one is stored
            try:
                loaded = self._load(session, building_id, index_id)
            except StorageUnavailable:
                if current is not None:
                    return current  # the newer version is tried again at the next poll
                raise
            return loaded or current

    def unavailable_ids(self) -> list[int]:
        """Buildings whose stored index could not be loaded, in id order."""
        with self._lock:
            return sorted(self._unavailable)

    def peek(self, building_id: int) -> tuple[ServingIndex | None, str | None]:
        """(serving index or None, unavailable reason or None), without raising or loading."""
        with self._lock:
            return self._serving.get(building_id), self._unavailable.get(building_id)

    def swap(self, building_id: int, serving: ServingIndex) -> bool:
        """Serve ``serving`` from now on, unless a newer version already serves or the
        building was deleted (a load or a training that finished after the delete).
        Answers whether it serves."""
        if self._query_graph:
            serving.map_index.quantizer.build_graph()  # outside the lock: it takes a moment
        with self._lock:
            if building_id in self._deleted:
                log.info("building %s: deleted; its index version %s is not served", building_id, serving.version)
                return False
            current = self._serving.get(building_id)
            if current is not None and current.version > serving.version:
                log.warning(
                    "building %s: not going back from version %s to %s", building_id, current.version, serving.version
                )
                return False
            self._serving[building_id] = serving
            self._serving.move_to_end(building_id)
            self._unavailable.pop(building_id, None)
            self._failed.pop(building_id, None)
            while self._max_loaded > 0 and len(self._serving) > self._max_loaded:
                evicted, _ = self._serving.popitem(last=False)
                self._checked.pop(evicted, None)
                log.info("building %s: index evicted (WAYFINDER_MAX_LOADED_INDEXES=%s)", evicted, self._max_loaded)
        return True

    def loaded_ids(self) -> list[int]:
        """Buildings with an index in memory, least recently used first."""
        with self._lock:
            return list(self._serving)

    def mark_unavailable(self, building_id: int, reason: str) -> None:
        with self._lock:
            self._serving.pop(building_id, None)
            self._unavailable[building_id] = reason

    def forget(self, building_id: int) -> None:
        """The building is not in the database: ``drop`` it if this process held its index
        or its unavailable reason (it was deleted, perhaps through another process sharing
        the database). An id it never knew is left alone, since it may be created later."""
        with self._lock:
            known = building_id in self._serving or building_id in self._unavailable
        if known:
            self.drop(building_id)

    def drop(self, building_id: int) -> None:
        """Forget a deleted building for good: a load or a training of it still under way
        is not served when it finishes."""
        with self._lock:
            self._deleted.add(building_id)
            self._serving.pop(building_id, None)
            self._unavailable.pop(building_id, None)
            self._checked.pop(building_id, None)
            self._failed.pop(building_id, None)
            self._loading.pop(building_id, None)
