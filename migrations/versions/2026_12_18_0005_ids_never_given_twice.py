"""Ids that SQLite never gives twice: AUTOINCREMENT on the tables whose ids name things.

Without it SQLite gives a new row the largest id in use plus one, so deleting the
newest image and uploading another gave the new image the deleted one's id: an
incremental training saw no change, kept the deleted image's features under its old
tag and never indexed the new one. A building deleted while it trained came back, by
id, as the next building created, and its job saved the deleted building's index for
it. PostgreSQL's sequences never give an id twice, so there this migration does nothing.

SQLite cannot add AUTOINCREMENT to a table, so each table is copied into a new one
(the procedure of https://www.sqlite.org/lang_altertable.html, section 7), its rows
with their ids, and its indexes made again. Foreign keys are off meanwhile: with them
on, dropping the old ``buildings`` would delete every row that cascades from it. The
copy derives each new table from the table's own ``CREATE TABLE`` text, so columns
added by later migrations come along, and the step checks what it changed.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-18
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: The tables whose ids reach clients or other rows' meaning (indexes name their images by id).
TABLES = ("buildings", "images", "vocabularies", "indexes", "jobs", "walks")


PLAIN_ID = "id INTEGER NOT NULL, "
AUTOINCREMENT_ID = "id INTEGER NOT NULL PRIMARY KEY AUTOINCREMENT, "


def _primary_key(table: str) -> str:
    return f"CONSTRAINT pk_{table} PRIMARY KEY (id), "


def _with_autoincrement(table: str, sql: str) -> str:
    if PLAIN_ID not in sql or _primary_key(table) not in sql:
        raise RuntimeError(f"{table}: unexpected schema, not changed: {sql}")
    return sql.replace(PLAIN_ID, AUTOINCREMENT_ID, 1).replace(_primary_key(table), "", 1)


def _without_autoincrement(table: str, sql: str) -> str:
    if AUTOINCREMENT_ID not in sql or "CONSTRAINT " not in sql:
        raise RuntimeError(f"{table}: unexpected schema, not changed: {sql}")
    sql = sql.replace(AUTOINCREMENT_ID, PLAIN_ID, 1)
    # The named primary key goes back where the initial migration put it: first of the constraints.
    head, _, tail = sql.partition("CONSTRAINT ")
    return f"{head}{_primary_key(table)}CONSTRAINT {tail}"


def _copy_tables(rewrite) -> None:
    bind = op.get_bind()
    if bind.dialect.name != "sqlite":
        return
    # PRAGMA foreign_keys is ignored inside a transaction: end the migrations' one first.
    with op.get_context().autocommit_block():
        bind.exec_driver_sql("PRAGMA foreign_keys=OFF")
    if bind.exec_driver_sql("PRAGMA foreign_keys").scalar():
        raise RuntimeError("foreign keys could not be turned off; the tables were not copied")
    for table in TABLES:
        (sql,) = bind.exec_driver_sql("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = ?", (table,)).one()
        indexes = [
            row[0]
            for row in bind.exec_driver_sql(
                "SELECT sql FROM sqlite_master WHERE type = 'index' AND tbl_name = ? AND sql IS NOT NULL", (table,)
            )
        ]
        count = bind.exec_driver_sql(f'SELECT count(*) FROM "{table}"').scalar()
        created = rewrite(table, sql)
        name_at = created.index("(")
        bind.exec_driver_sql(f'CREATE TABLE "_new_{table}" {created[name_at:]}')
        bind.exec_driver_sql(f'INSERT INTO "_new_{table}" SELECT * FROM "{table}"')
        bind.exec_driver_sql(f'DROP TABLE "{table}"')
        bind.exec_driver_sql(f'ALTER TABLE "_new_{table}" RENAME TO "{table}"')
        for index_sql in indexes:
            bind.exec_driver_sql(index_sql)
        if bind.exec_driver_sql(f'SELECT count(*) FROM "{table}"').scalar() != count:
            raise RuntimeError(f"{table}: the copy lost rows")
    broken = bind.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
    if broken:
        raise RuntimeError(f"the copied tables break {len(broken)} foreign keys, e.g. {broken[0]}")
    # The migration's connection is closed after it (app.db.migrate_to_head); a new one
    # turns foreign keys on again (app.db._sqlite_pragmas).


def upgrade() -> None:
    _copy_tables(_with_autoincrement)


def downgrade() -> None:
    _copy_tables(_without_autoincrement)
    bind = op.get_bind()
    if bind.dialect.name == "sqlite":
        placeholders = ", ".join("?" for _ in TABLES)
        bind.exec_driver_sql(f"DELETE FROM sqlite_sequence WHERE name IN ({placeholders})", TABLES)
