"""Fixtures of the fault tests: ``servers`` (real server processes) and ``tmpfs``."""

from tests.faults.server import servers, tmpfs  # noqa: F401  (pytest finds fixtures by name)
