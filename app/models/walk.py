from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, CheckConstraint, Float, ForeignKey, Integer, LargeBinary, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import IDS_NEVER_REUSED, Base, UTCDateTime, utcnow

__all__ = ["Walk", "WalkUpload", "WalkKeyframe", "WALK_STATES", "WALK_MODES", "WALK_SOURCES"]

#: queued -> processing -> stored (mapped) | proposed (learn=propose) -> stored; or failed.
WALK_STATES = ("queued", "processing", "proposed", "stored", "failed")
WALK_MODES = ("map", "propose")
WALK_SOURCES = ("video", "files")


class Walk(Base):
    """One walk-through upload and what became of it.

    ``segments`` is the request's ``[{"start_s", "end_s", "tag"}]`` (or None);
    ``proposal`` the learn=propose job's segments; ``result`` what was stored.
    """

    __tablename__ = "walks"
    __table_args__ = (
        CheckConstraint("state IN ('queued', 'processing', 'proposed', 'stored', 'failed')", name="state_known"),
        CheckConstraint("mode IN ('map', 'propose')", name="mode_known"),
        CheckConstraint("source IN ('video', 'files')", name="source_known"),
        IDS_NEVER_REUSED,
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    building_id: Mapped[int] = mapped_column(ForeignKey("buildings.id", ondelete="CASCADE"), index=True)
    # SET NULL: job rows may be pruned without losing the walk's own record.
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True)
    name: Mapped[str] = mapped_column(String(200))
    mode: Mapped[str] = mapped_column(String(16))
    source: Mapped[str] = mapped_column(String(16))
    state: Mapped[str] = mapped_column(String(16), default="queued")
    tag: Mapped[str | None] = mapped_column(String(200), nullable=True)
    segments: Mapped[list | None] = mapped_column(JSON, nullable=True)
    proposal: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    result: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)


class WalkUpload(Base):
    """The uploaded bytes of a walk until its job has run: the video (one row,
    ``position`` 0) or the frames (``position`` = order in the sequence)."""

    __tablename__ = "walk_uploads"
    __table_args__ = (UniqueConstraint("walk_id", "position"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    walk_id: Mapped[int] = mapped_column(ForeignKey("walks.id", ondelete="CASCADE"), index=True)
    position: Mapped[int] = mapped_column(Integer)
    filename: Mapped[str] = mapped_column(String(300))
    content: Mapped[bytes] = mapped_column(LargeBinary)


class WalkKeyframe(Base):
    """A key frame of a proposed walk, kept (JPEG or the uploaded still) until the
    proposal is confirmed or the walk is deleted. ``segment`` indexes the proposal."""

    __tablename__ = "walk_keyframes"
    __table_args__ = (UniqueConstraint("walk_id", "position"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    walk_id: Mapped[int] = mapped_column(ForeignKey("walks.id", ondelete="CASCADE"), index=True)
    position: Mapped[int] = mapped_column(Integer)
    frame: Mapped[int] = mapped_column(Integer)
    timestamp_s: Mapped[float] = mapped_column(Float)
    segment: Mapped[int] = mapped_column(Integer)
    filename: Mapped[str] = mapped_column(String(300))
    content: Mapped[bytes] = mapped_column(LargeBinary)
