from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, ForeignKey, Integer, LargeBinary, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import IDS_NEVER_REUSED, Base, UTCDateTime, utcnow

__all__ = ["Vocabulary", "MapIndexRecord"]


class Vocabulary(Base):
    """k-means centroids, (size, 128) float32 bytes, with the config that trained them."""

    __tablename__ = "vocabularies"
    __table_args__ = IDS_NEVER_REUSED

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    building_id: Mapped[int] = mapped_column(ForeignKey("buildings.id", ondelete="CASCADE"), index=True)
    size: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict] = mapped_column(JSON)
    centroids: Mapped[bytes] = mapped_column(LargeBinary)
    n_descriptors: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class MapIndexRecord(Base):
    """One trained index version of a building: ``MapIndex.to_bytes()`` and its recipe."""

    __tablename__ = "indexes"
    __table_args__ = (UniqueConstraint("building_id", "version"), IDS_NEVER_REUSED)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    building_id: Mapped[int] = mapped_column(ForeignKey("buildings.id", ondelete="CASCADE"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    vocabulary_id: Mapped[int] = mapped_column(ForeignKey("vocabularies.id", ondelete="CASCADE"))
    # Deferred: tens of MB per version, read only when an index is loaded or exported.
    blob: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    config: Mapped[dict] = mapped_column(JSON)
    n_images: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
