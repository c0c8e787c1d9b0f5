"""The audit log of admin mutations, and the count of mutations refused for their token.

An admin mutation's row is written in the mutation's own transaction (``app.deps.get_session``
adds it before the commit), so a change carried out always has its row and a change rolled
back has none from that transaction; written after the answer in a transaction of its own,
it waited for the write lock a second time and was lost under contention. A mutation that
fails is recorded by ``app.main`` once its answer is sent, in a transaction of its own.

A request without the admin token costs no database write at all: it is counted in memory
and logged at most once a minute (``RefusedWrites``). Written to the table, an anonymous
flood of them added a row each and slowed the admin's own writes.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy.orm import Session

from app.models import AuditLog

__all__ = ["PendingAudit", "RefusedWrites", "add_audit_row", "AUDIT_STATE"]

log = logging.getLogger("app.audit")

#: The request-state attribute (``request.state``) holding an admin mutation's ``PendingAudit``.
AUDIT_STATE = "audit"
#: Characters of a route stored (the column's length).
_ROUTE_CHARS = 300


@dataclass
class PendingAudit:
    """An admin mutation being served; ``written`` once its row is committed."""

    method: str
    written: bool = False


def add_audit_row(session: Session, route: str, method: str, actor: str, status: int) -> None:
    """Add one audit row to ``session``'s transaction; the token itself is never stored."""
    session.add(AuditLog(route=route[:_ROUTE_CHARS], method=method, actor=actor, outcome_status=status))


class RefusedWrites:
    """Mutations refused for a missing or wrong admin token, counted in memory and logged
    at most once every ``every_s``: the first at once, the rest as counts in the next line."""

    def __init__(self, every_s: float = 60.0, clock: Callable[[], float] = time.monotonic) -> None:
        self._every_s, self._clock = every_s, clock
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._last: float | None = None
        self.total = 0

    def note(self, method: str, path: str) -> None:
        with self._lock:
            self.total += 1
            self._counts[method] += 1
            now = self._clock()
            if self._last is not None and now - self._last < self._every_s:
                return
            counts = ", ".join(f"{m} {n}" for m, n in sorted(self._counts.items()))
            since = "" if self._last is None else f" in the last {now - self._last:.0f} s"
            self._counts.clear()
            self._last = now
        # ascii(): the path is the client's, and must not start a line of its own in the log.
        log.warning(
            "refused write requests without the admin token%s: %s (latest %s %s)",
            since,
            counts,
            method,
            ascii(path[:120]),
        )
