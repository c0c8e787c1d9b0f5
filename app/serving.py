"""The serving indexes: one trained ``MapIndex`` per building, held in memory.

``IndexRegistry`` is created in the lifespan, filled by ``load_all`` from the
database, and swapped atomically when training succeeds. A building whose stored
index cannot be loaded is marked unavailable with the reason; the others keep
serving. Every method is thread-safe.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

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
    """Rebuild the stored index ``index_id``: vocabulary, blob and the images' features.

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
    rows = session.execute(
        select(ImageFeatures.image_id, ImageFeatures.keypoints, ImageFeatures.descriptors)
        .join(Image, Image.id == ImageFeatures.image_id)
        .where(Image.building_id == building_id)
    )
    images = {image_id: features.from_blobs(kp, desc) for image_id, kp, desc in rows}
    dropped = tuple(int(i) for i in MapIndex.stored_image_ids(record.blob) if int(i) not in images)
    map_index = MapIndex.from_bytes(record.blob, centroids, images, drop_missing=True)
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
    """Per building: a ``ServingIndex``, or the reason the stored one is unavailable."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._serving: dict[int, ServingIndex] = {}
        self._unavailable: dict[int, str] = {}

    def load_all(self, session_factory: sessionmaker[Session]) -> None:
        """Load every building's serving index; a failure marks only that building."""
        with session_factory() as session:
            targets = session.execute(
                select(Building.id, Building.serving_index_id).where(Building.serving_index_id.is_not(None))
            ).all()
            for building_id, index_id in targets:
                try:
                    serving = load_serving_index(session, building_id, index_id)
                except Exception as exc:  # one damaged index must not stop the others
                    reason = f"stored index {index_id} could not be loaded: {exc}"
                    log.warning("building %s: %s", building_id, reason)
                    self.mark_unavailable(building_id, reason)
                else:
                    self.swap(building_id, serving)
                    log.info("building %s: serving index version %s", building_id, serving.version)

    def get(self, building_id: int) -> ServingIndex:
        """The serving index, or ``NotTrained`` / ``IndexUnavailable``."""
        with self._lock:
            serving = self._serving.get(building_id)
            reason = self._unavailable.get(building_id)
        if serving is not None:
            return serving
        if reason is not None:
            raise IndexUnavailable(f"building {building_id}: {reason}")
        raise NotTrained(f"building {building_id} has no trained index yet; POST /v1/buildings/{building_id}/train")

    def unavailable_ids(self) -> list[int]:
        """Buildings whose stored index could not be loaded, in id order."""
        with self._lock:
            return sorted(self._unavailable)

    def peek(self, building_id: int) -> tuple[ServingIndex | None, str | None]:
        """(serving index or None, unavailable reason or None), without raising."""
        with self._lock:
            return self._serving.get(building_id), self._unavailable.get(building_id)

    def swap(self, building_id: int, serving: ServingIndex) -> None:
        with self._lock:
            self._serving[building_id] = serving
            self._unavailable.pop(building_id, None)

    def mark_unavailable(self, building_id: int, reason: str) -> None:
        with self._lock:
            self._serving.pop(building_id, None)
            self._unavailable[building_id] = reason

    def drop(self, building_id: int) -> None:
        with self._lock:
            self._serving.pop(building_id, None)
            self._unavailable.pop(building_id, None)
