"""At most one queued or running job of a kind per building (a partial unique index).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_ACTIVE = sa.text("state IN ('queued', 'running')")


def upgrade() -> None:
    # A database from before this revision may already hold duplicate queued jobs;
    # keep the oldest of each set, fail the others, so the index can be created.
    op.execute(
        "UPDATE jobs SET state = 'failed', error = 'superseded by an earlier queued job', "
        "message = 'failed' WHERE state IN ('queued', 'running') AND id NOT IN ("
        "SELECT MIN(id) FROM jobs WHERE state IN ('queued', 'running') GROUP BY building_id, kind)"
    )
    op.create_index(
        "ix_jobs_one_active",
        "jobs",
        ["building_id", "kind"],
        unique=True,
        sqlite_where=_ACTIVE,
        postgresql_where=_ACTIVE,
    )


def downgrade() -> None:
    op.drop_index("ix_jobs_one_active", table_name="jobs", sqlite_where=_ACTIVE, postgresql_where=_ACTIVE)
