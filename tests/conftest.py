"""Shared fixtures: real migrated databases (SQLite files in ``tmp_path``, or PostgreSQL) and the real app.

With ``WAYFINDER_TEST_DATABASE_URL`` set (a ``postgresql+psycopg://`` URL of a server,
e.g. its maintenance database ``.../postgres``; ``tests/pg_test_server.sh start``
starts a throwaway one), each test's database is instead a fresh PostgreSQL database
(``CREATE DATABASE`` with a unique name, dropped at teardown), and tests marked
``@pytest.mark.sqlite_only("why")`` are skipped. Unset, nothing changes.

- ``database_url`` -> the URL of this test's database (not yet migrated): the SQLite
  file ``tmp_path / "wayfinder.db"``, or a fresh PostgreSQL database.
- ``settings_factory(**overrides)`` -> ``Settings`` on that database, migrated
  (the same database on every call of one test, so a second app built from it is a
  "restart"). Pass ``database_url=...`` to use another file.
- ``app_client`` -> a ``TestClient`` with the lifespan running and the admin token set.
- ``admin_headers`` -> ``{"Authorization": "Bearer <admin token>"}``.
- ``make_client(settings)`` -> context manager giving another ``TestClient`` (e.g. a restart).
- ``trained_building`` -> ``(client, building_id, info)`` for a building trained on
  synthetic scenes: ``info`` is a ``TrainedBuilding`` with ``tags`` (the node tags,
  ``"place-0"`` .. ``"place-2"``), ``images`` (tag -> list of image ids), ``textures``
  (tag -> the (H, W) uint8 place texture, to make query views with
  ``tests.utils.scenes.view(texture, seed)``), ``job`` (the finished job body) and
  ``headers`` (admin headers). Training uses ``vocabulary_size=50`` to stay fast.
"""

from __future__ import annotations

import os
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, create_engine, make_url
from sqlalchemy.pool import NullPool

from app.config import Settings
from app.db import migrate_to_head
from app.main import create_app
from tests.utils import scenes

ADMIN_TOKEN = "test-admin-token"

#: A PostgreSQL server to run the tests on instead of SQLite files (None: SQLite).
TEST_DATABASE_URL: str | None = os.environ.get("WAYFINDER_TEST_DATABASE_URL") or None
ON_POSTGRES = TEST_DATABASE_URL is not None


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "sqlite_only(reason): the test needs the SQLite backend; skipped when "
        "WAYFINDER_TEST_DATABASE_URL selects PostgreSQL",
    )
    if TEST_DATABASE_URL is not None and not TEST_DATABASE_URL.startswith("postgresql"):
        raise pytest.UsageError("WAYFINDER_TEST_DATABASE_URL must be a postgresql+psycopg:// URL of a server")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not ON_POSTGRES:
        return
    for item in items:
        marker = item.get_closest_marker("sqlite_only")
        if marker is not None:
            why = marker.args[0] if marker.args else marker.kwargs.get("reason", "needs SQLite")
            item.add_marker(pytest.mark.skip(reason=f"SQLite only: {why}"))


@pytest.fixture(scope="session")
def _postgres_admin() -> Iterator[Engine]:
    """An AUTOCOMMIT engine on the server's maintenance database (CREATE/DROP DATABASE)."""
    engine = create_engine(TEST_DATABASE_URL, isolation_level="AUTOCOMMIT", poolclass=NullPool)
    yield engine
    engine.dispose()


@pytest.fixture
def database_factory(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[[str], str]]:
    """``make(name)`` -> the URL of a new, empty database of this test: the SQLite file
    ``tmp_path / f"{name}.db"``, or on PostgreSQL a fresh database dropped at teardown."""
    created: list[str] = []

    def make(name: str) -> str:
        if not ON_POSTGRES:
            return f"sqlite:///{tmp_path / f'{name}.db'}"
        admin = request.getfixturevalue("_postgres_admin")
        database = f"wft_{uuid.uuid4().hex[:16]}"
        with admin.connect() as connection:
            connection.exec_driver_sql(f'CREATE DATABASE "{database}"')
        created.append(database)
        return make_url(TEST_DATABASE_URL).set(database=database).render_as_string(hide_password=False)

    yield make
    if created:
        admin = request.getfixturevalue("_postgres_admin")
        with admin.connect() as connection:
            for database in created:
                # FORCE: an app or thread of the test may still hold a pooled connection.
                connection.exec_driver_sql(f'DROP DATABASE IF EXISTS "{database}" WITH (FORCE)')


@pytest.fixture
def database_url(database_factory) -> str:
    return database_factory("wayfinder")


@pytest.fixture
def settings_factory(database_url: str) -> Callable[..., Settings]:
    migrated: set[str] = set()

    def make(**overrides) -> Settings:
        values = {"database_url": database_url, "admin_token": ADMIN_TOKEN}
        values.update(overrides)
        settings = Settings(**values)
        if settings.database_url not in migrated:
            migrate_to_head(settings.database_url)
            migrated.add(settings.database_url)
        return settings

    return make


@pytest.fixture
def make_client() -> Callable[[Settings], contextmanager[TestClient]]:
    @contextmanager
    def make(settings: Settings) -> Iterator[TestClient]:
        with TestClient(create_app(settings)) as client:
            yield client

    return make


@pytest.fixture
def admin_headers() -> dict[str, str]:
    return {"Authorization": f"Bearer {ADMIN_TOKEN}"}


@pytest.fixture
def app_client(settings_factory, make_client) -> Iterator[TestClient]:
    with make_client(settings_factory()) as client:
        yield client


def wait_for_job(client: TestClient, job_id: int, headers: dict[str, str], timeout_s: float = 120.0) -> dict:
    """Poll ``GET /v1/jobs/{job_id}`` until it succeeds or fails; returns the body."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        body = client.get(f"/v1/jobs/{job_id}", headers=headers).json()
        if body["state"] in ("succeeded", "failed"):
            return body
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not finish in {timeout_s}s: {body}")


@dataclass
class TrainedBuilding:
    tags: list[str]
    images: dict[str, list[int]] = field(default_factory=dict)
    textures: dict[str, np.ndarray] = field(default_factory=dict)
    job: dict = field(default_factory=dict)
    headers: dict[str, str] = field(default_factory=dict)


def graph_for(tags: list[str]) -> dict:
    nodes = [{"tag": tag, "name": tag.replace("-", " ").title(), "floor": 0} for tag in tags]
    edges = [{"from": a, "to": b, "steps": 10 + i} for i, (a, b) in enumerate(zip(tags, tags[1:], strict=False))]
    return {"nodes": nodes, "edges": edges}


def build_trained(
    client: TestClient,
    headers: dict[str, str],
    name: str = "Synthetic Tower",
    n_places: int = 3,
    views_per_place: int = 2,
    vocabulary_size: int | None = 50,
    image_size: tuple[int, int] = (640, 480),
    sizes: dict[str, tuple[int, int]] | None = None,
) -> tuple[int, TrainedBuilding]:
    """Create, map and train a building of ``n_places`` synthetic places, their photos
    ``image_size`` (width, height) pixels, or ``sizes[tag]``; returns (id, info)."""
    tags = [f"place-{i}" for i in range(n_places)]
    building_id = client.post("/v1/buildings", json={"name": name}, headers=headers).json()["id"]
    response = client.put(f"/v1/buildings/{building_id}/graph", json=graph_for(tags), headers=headers)
    assert response.status_code == 200, response.text
    info = TrainedBuilding(tags=tags, headers=headers)
    for p, tag in enumerate(tags):
        texture = scenes.place_texture(100 + p, (sizes or {}).get(tag, image_size))
        info.textures[tag] = texture
        files = [
            ("files", (f"{tag}-{i}.jpg", scenes.encode_jpeg(image), "image/jpeg"))
            for i, image in enumerate(scenes.sequence(texture, 1000 * (p + 1), views_per_place))
        ]
        response = client.post(
            f"/v1/buildings/{building_id}/images",
            files=files,
            data={"tag": tag, "walk": f"walk-{p}", "order": "1"},
            headers=headers,
        )
        assert response.status_code == 201, response.text
        info.images[tag] = [image["id"] for image in response.json()["images"]]
    response = client.post(
        f"/v1/buildings/{building_id}/train", json={"vocabulary_size": vocabulary_size}, headers=headers
    )
    assert response.status_code == 202, response.text
    info.job = wait_for_job(client, response.json()["job_id"], headers)
    assert info.job["state"] == "succeeded", info.job
    return building_id, info


@pytest.fixture
def trained_building(app_client, admin_headers) -> tuple[TestClient, int, TrainedBuilding]:
    building_id, info = build_trained(app_client, admin_headers)
    return app_client, building_id, info
