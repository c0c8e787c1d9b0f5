"""Walk-through uploads: walks, their uploaded bytes until processed, and proposed key frames.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "walks",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("building_id", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("mode", sa.String(length=16), nullable=False),
        sa.Column("source", sa.String(length=16), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("tag", sa.String(length=200), nullable=True),
        sa.Column("segments", sa.JSON(), nullable=True),
        sa.Column("proposal", sa.JSON(), nullable=True),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("mode IN ('map', 'propose')", name=op.f("ck_walks_mode_known")),
        sa.CheckConstraint("source IN ('video', 'files')", name=op.f("ck_walks_source_known")),
        sa.CheckConstraint(
            "state IN ('queued', 'processing', 'proposed', 'stored', 'failed')", name=op.f("ck_walks_state_known")
        ),
        sa.ForeignKeyConstraint(
            ["building_id"], ["buildings.id"], name=op.f("fk_walks_building_id_buildings"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], name=op.f("fk_walks_job_id_jobs"), ondelete="SET NULL"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_walks")),
    )
    with op.batch_alter_table("walks", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_walks_building_id"), ["building_id"], unique=False)

    op.create_table(
        "walk_keyframes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("walk_id", sa.Integer(), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("frame", sa.Integer(), nullable=False),
        sa.Column("timestamp_s", sa.Float(), nullable=False),
        sa.Column("segment", sa.Integer(), nullable=False),
        sa.Column("filename", sa.String(length=300), nullable=False),
        sa.Column("content", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["walk_id"], ["walks.id"], name=op.f("fk_walk_keyframes_walk_id_walks"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_walk_keyframes")),
        sa.UniqueConstraint("walk_id", "position", name=op.f("uq_walk_keyframes_walk_id_position")),
    )
    with op.batch_alter_table("walk_keyframes", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_walk_keyframes_walk_id"), ["walk_id"], unique=False)

    op.create_table(
        "walk_uploads",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("walk_id", sa.Integer(), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("filename", sa.String(length=300), nullable=False),
        sa.Column("content", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["walk_id"], ["walks.id"], name=op.f("fk_walk_uploads_walk_id_walks"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_walk_uploads")),
        sa.UniqueConstraint("walk_id", "position", name=op.f("uq_walk_uploads_walk_id_position")),
    )
    with op.batch_alter_table("walk_uploads", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_walk_uploads_walk_id"), ["walk_id"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("walk_uploads", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_walk_uploads_walk_id"))

    op.drop_table("walk_uploads")
    with op.batch_alter_table("walk_keyframes", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_walk_keyframes_walk_id"))

    op.drop_table("walk_keyframes")
    with op.batch_alter_table("walks", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_walks_building_id"))

    op.drop_table("walks")
