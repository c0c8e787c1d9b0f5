"""Fixtures of the fault tests: ``servers`` (real server processes) and ``tmpfs``."""

import pytest

from tests.faults.server import servers, tmpfs  # noqa: F401  (pytest finds fixtures by name)

# These fault tests run on a SQLite file of their own (not the ``database_url`` fixture),
# so with WAYFINDER_TEST_DATABASE_URL set they are skipped rather than re-run on SQLite.
# test_workers.py uses ``database_url`` and runs on both.
_SQLITE_ONLY = {
    "test_storage.py": "a full / read-only disk is a tmpfs holding the SQLite file",
    "test_storage_errors.py": "SQLite result codes via PRAGMA max_page_count and a read-only file URI",
    "test_index_damage.py": "damages the stored index inside the SQLite file with sqlite3",
    "test_kill.py": "ServerPool serves a SQLite file (not yet ported to PostgreSQL)",
}


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        reason = _SQLITE_ONLY.get(item.path.name) if item.path.parent.name == "faults" else None
        if reason is not None:
            item.add_marker(pytest.mark.sqlite_only(reason))
