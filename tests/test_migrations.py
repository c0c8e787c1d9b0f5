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
