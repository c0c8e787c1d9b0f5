"""buildings.graph_version: a count of the graph's replacements, which servers key their
cached graphs on.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-18
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


# Plain ALTER TABLE, not batch mode: a batch would copy ``buildings`` and drop the old
# table, and with SQLite's foreign keys on, dropping it deletes every row that cascades
# from a building (images, graphs, indexes). SQLite has had ADD and DROP COLUMN since 3.35.


def upgrade() -> None:
    op.add_column("buildings", sa.Column("graph_version", sa.Integer(), server_default="0", nullable=False))


def downgrade() -> None:
    op.drop_column("buildings", "graph_version")
