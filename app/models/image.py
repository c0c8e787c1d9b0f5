from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, ForeignKey, Integer, LargeBinary, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from app.models.base import IDS_NEVER_REUSED, Base, UTCDateTime, utcnow

__all__ = ["Image", "ImageFeatures", "MAX_WALK_ORDER"]

#: The largest position an image can have in its walk (uploads, archives).
MAX_WALK_ORDER = 100_000_000


class Image(Base):
    """One mapped photo: the original encoded bytes, where it was taken, and its walk position.

    ``node_id`` is RESTRICT: a node that still has images cannot be deleted.
    """

    __tablename__ = "images"
    __table_args__ = (UniqueConstraint("building_id", "sha256"), IDS_NEVER_REUSED)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    building_id: Mapped[int] = mapped_column(ForeignKey("buildings.id", ondelete="CASCADE"), index=True)
    node_id: Mapped[int] = mapped_column(ForeignKey("nodes.id", ondelete="RESTRICT"), index=True)
    walk: Mapped[str | None] = mapped_column(String(200), nullable=True)
    order: Mapped[int | None] = mapped_column(Integer, nullable=True)
    content: Mapped[bytes] = mapped_column(LargeBinary)
    content_type: Mapped[str] = mapped_column(String(32))
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))
    byte_size: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    features: Mapped[ImageFeatures | None] = relationship(
        cascade="all, delete-orphan", passive_deletes=True, uselist=False, lazy="raise"
    )


class ImageFeatures(Base):
    """SIFT of one image, extracted at ingest: (N, 2) float32 keypoints and (N, 128) uint8
    raw SIFT, as ``app.vision.features.to_blobs`` writes them. ``config`` is the
    ``FeatureConfig`` that produced them."""

    __tablename__ = "image_features"

    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"), primary_key=True)
    n_keypoints: Mapped[int] = mapped_column(Integer)
    keypoints: Mapped[bytes] = mapped_column(LargeBinary)
    descriptors: Mapped[bytes] = mapped_column(LargeBinary)
    analysed_width: Mapped[int] = mapped_column(Integer)
    analysed_height: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict] = mapped_column(JSON)
