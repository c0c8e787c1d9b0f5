from __future__ import annotations

from datetime import datetime

from sqlalchemy import ForeignKey, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import IDS_NEVER_REUSED, Base, UTCDateTime, utcnow

__all__ = ["Building"]


class Building(Base):
    """A mapped building. ``serving_index_id`` is the index that localization uses.
    ``graph_version`` counts the replacements of its graph (``services.graph.replace_graph``),
    so that a server can keep the graph it read until the stored one changes."""

    __tablename__ = "buildings"
    __table_args__ = IDS_NEVER_REUSED

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    graph_version: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    serving_index_id: Mapped[int | None] = mapped_column(
        ForeignKey("indexes.id", ondelete="SET NULL", use_alter=True), nullable=True
    )
