from __future__ import annotations

from sqlalchemy import Boolean, CheckConstraint, Float, ForeignKey, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from app.models.base import Base

__all__ = ["Node", "Edge", "VIA_VALUES"]

VIA_VALUES = ("walk", "stairs", "elevator")


class Node(Base):
    """A place of the building's graph; images are tagged with a node's ``tag``."""

    __tablename__ = "nodes"
    __table_args__ = (UniqueConstraint("building_id", "tag"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    building_id: Mapped[int] = mapped_column(ForeignKey("buildings.id", ondelete="CASCADE"), index=True)
    tag: Mapped[str] = mapped_column(String(200))
    name: Mapped[str] = mapped_column(String(200))
    floor: Mapped[int | None] = mapped_column(Integer, nullable=True)
    x: Mapped[float | None] = mapped_column(Float, nullable=True)
    y: Mapped[float | None] = mapped_column(Float, nullable=True)


class Edge(Base):
    """A walkable link between two nodes, measured in steps."""

    __tablename__ = "edges"
    __table_args__ = (
        CheckConstraint("steps > 0", name="steps_positive"),
        CheckConstraint("via IN ('walk', 'stairs', 'elevator')", name="via_known"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    building_id: Mapped[int] = mapped_column(ForeignKey("buildings.id", ondelete="CASCADE"), index=True)
    from_node_id: Mapped[int] = mapped_column(ForeignKey("nodes.id", ondelete="CASCADE"))
    to_node_id: Mapped[int] = mapped_column(ForeignKey("nodes.id", ondelete="CASCADE"))
    steps: Mapped[int] = mapped_column(Integer)
    via: Mapped[str] = mapped_column(String(16), default="walk")
    bidirectional: Mapped[bool] = mapped_column(Boolean, default=True)
