from __future__ import annotations

from datetime import datetime

from sqlalchemy import Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import Base, UTCDateTime, utcnow

__all__ = ["AuditLog"]


class AuditLog(Base):
    """One admin mutation: who (``actor``: "admin" or "anonymous"), what, and the status."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)
    route: Mapped[str] = mapped_column(String(300))
    method: Mapped[str] = mapped_column(String(10))
    actor: Mapped[str] = mapped_column(String(32))
    outcome_status: Mapped[int] = mapped_column(Integer)
