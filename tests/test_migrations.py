from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect

from app.db import _alembic_config, create_engine_from_url, current_revision, head_revision, migrate_to_head
from app.models import Base


def test_upgrade_downgrade_upgrade_and_metadata_matches(database_factory):
    url = database_factory("m")
    migrate_to_head(url)
    command.downgrade(_alembic_config(url), "base")
    engine = create_engine_from_url(url)
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    migrate_to_head(url)
    assert current_revision(engine) == head_revision()
    with engine.connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        assert compare_metadata(context, Base.metadata) == []
        if engine.dialect.name == "sqlite":
            assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
    engine.dispose()


def test_app_refuses_an_unmigrated_database(database_factory):
    import pytest
    from fastapi.testclient import TestClient

    from app.config import Settings
    from app.main import create_app

    settings = Settings(database_url=database_factory("empty"), admin_token="x")
    with pytest.raises(RuntimeError, match="migration"):
        with TestClient(create_app(settings)):
            pass


def test_the_graph_version_migration_keeps_every_building_row_and_what_hangs_from_it(database_factory):
    from sqlalchemy import text

    url = database_factory("gv")
    migrate_to_head(url)
    engine = create_engine_from_url(url)
    with engine.begin() as connection:
        connection.execute(text("INSERT INTO buildings (id, name, created_at) VALUES (1, 'Tower', CURRENT_TIMESTAMP)"))
        connection.execute(text("INSERT INTO nodes (building_id, tag, name) VALUES (1, 'lobby', 'Lobby')"))
    command.downgrade(_alembic_config(url), "0003")
    with engine.connect() as connection:
        assert "graph_version" not in {c["name"] for c in inspect(connection).get_columns("buildings")}
        # Copying the table (batch mode) and dropping the old one would have cascaded to the nodes.
        assert connection.execute(text("SELECT count(*) FROM nodes")).scalar() == 1
    migrate_to_head(url)
    with engine.connect() as connection:
        assert connection.execute(text("SELECT graph_version FROM buildings")).scalar() == 0
        assert connection.execute(text("SELECT count(*) FROM nodes")).scalar() == 1
    engine.dispose()


def test_ids_are_never_given_twice_and_the_id_migration_keeps_every_row(database_factory):
    from sqlalchemy import text

    url = database_factory("ids")
    command.upgrade(_alembic_config(url), "0004")
    engine = create_engine_from_url(url)

    def add_image(connection, sha: str) -> int:
        connection.execute(
            text(
                "INSERT INTO images (building_id, node_id, content, content_type, width, height, sha256, byte_size, "
                "created_at) VALUES (1, 1, :content, 'image/jpeg', 1, 1, :sha, 1, CURRENT_TIMESTAMP)"
            ),
            {"content": b"\xff", "sha": sha},
        )
        image_id = connection.execute(text("SELECT id FROM images WHERE sha256 = :sha"), {"sha": sha}).scalar()
        connection.execute(
            text(
                "INSERT INTO image_features (image_id, n_keypoints, keypoints, descriptors, analysed_width, "
                "analysed_height, config) VALUES (:id, 0, :empty, :empty, 1, 1, '{}')"
            ),
            {"id": image_id, "empty": b""},
        )
        return image_id

    with engine.begin() as connection:
        connection.execute(text("INSERT INTO buildings (name, created_at) VALUES ('Tower', CURRENT_TIMESTAMP)"))
        connection.execute(text("INSERT INTO nodes (building_id, tag, name) VALUES (1, 'lobby', 'Lobby')"))
        before = [add_image(connection, sha) for sha in ("a", "b")]
    migrate_to_head(url)

    def counts(connection) -> tuple[int, int, int, int]:
        return tuple(
            connection.execute(text(f"SELECT count(*) FROM {table}")).scalar()
            for table in ("buildings", "nodes", "images", "image_features")
        )

    with engine.begin() as connection:
        # Copying the tables with foreign keys on would have cascaded from the old buildings.
        assert counts(connection) == (1, 1, 2, 2)
        newest = add_image(connection, "c")
        connection.execute(text("DELETE FROM images WHERE id = :id"), {"id": newest})
        assert add_image(connection, "d") > newest > max(before)
    with engine.connect() as connection:
        if engine.dialect.name == "sqlite":
            tables = {
                name: sql
                for name, sql in connection.execute(text("SELECT name, sql FROM sqlite_master WHERE type = 'table'"))
            }
            chosen = {
                table.name for table in Base.metadata.sorted_tables if table.dialect_options["sqlite"]["autoincrement"]
            }
            assert chosen == {name for name, sql in tables.items() if "AUTOINCREMENT" in sql}
            assert {"buildings", "images", "indexes"} <= chosen
            assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall() == []
            indexes = {
                row[0] for row in connection.exec_driver_sql("SELECT name FROM sqlite_master WHERE type = 'index'")
            }
            assert {"ix_images_building_id", "ix_jobs_one_active", "ix_walks_building_id"} <= indexes
    command.downgrade(_alembic_config(url), "0004")
    with engine.connect() as connection:
        assert counts(connection) == (1, 1, 3, 3)
        if engine.dialect.name == "sqlite":
            assert (
                "AUTOINCREMENT"
                not in connection.execute(text("SELECT sql FROM sqlite_master WHERE name = 'images'")).scalar()
            )
    migrate_to_head(url)
    with engine.connect() as connection:
        assert counts(connection) == (1, 1, 3, 3)
    engine.dispose()
