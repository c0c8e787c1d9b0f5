"""Fixtures for the services' tests, which call the use cases without HTTP."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import create_engine_from_settings, create_session_factory


@pytest.fixture
def database(settings_factory) -> Iterator[tuple[Settings, sessionmaker[Session]]]:
    """``(settings, session factory)`` on a migrated database of this test's own."""
    settings = settings_factory()
    engine = create_engine_from_settings(settings)
    yield settings, create_session_factory(engine)
    engine.dispose()
