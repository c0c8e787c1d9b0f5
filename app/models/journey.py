from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, CheckConstraint, ForeignKey, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import Base, UTCDateTime, utcnow

__all__ = ["Journey", "JOURNEY_STATES"]

JOURNEY_STATES = ("active", "arrived")


class Journey(Base):
    """One user's trip through a building: the filter's belief and counts, never a photo.

    ``id`` is an unguessable token (``secrets.token_urlsafe``): whoever holds it can follow
    the journey, so it is never a serial. ``belief`` is ``journey.to_mapping``'s
    {tag: probability}; ``route`` the planned route's tags; ``version`` counts the updates,
    each of which must name the version it read (optimistic concurrency).
    """

    __tablename__ = "journeys"
    __table_args__ = (CheckConstraint("state IN ('active', 'arrived')", name="state_known"),)

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    building_id: Mapped[int] = mapped_column(ForeignKey("buildings.id", ondelete="CASCADE"), index=True)
    state: Mapped[str] = mapped_column(String(16), default="active")
    destination: Mapped[str | None] = mapped_column(String(200), nullable=True)
    route: Mapped[list | None] = mapped_column(JSON, nullable=True)
    belief: Mapped[dict] = mapped_column(JSON)
    observations: Mapped[int] = mapped_column(Integer, default=0)
    photos: Mapped[int] = mapped_column(Integer, default=0)
    steps: Mapped[int] = mapped_column(Integer, default=0)
    last_answer: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    version: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime, index=True)
