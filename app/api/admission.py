"""Admission control for the CPU-bound localize work (and the mapper's coverage report, which
runs the localizer too): a bounded queue and a per-client rate.

``AdmissionGate`` lets ``workers`` requests compute at once and at most ``queue_depth``
more wait for a slot. Past that a request is refused at once with ``Overloaded`` (503 and
``Retry-After``), so latency stays bounded under overload instead of growing with the
backlog: a phone that is told to retry in a second does better than one that waits ten.
An admitted request learns how many threads it may use: all ``workers`` when it computes
alone, its share when others compute too, so that one photo uses the idle cores without
crowding the requests of a busy server.

``RateLimiter`` is an optional token bucket per client address (``RateLimited``, 429).

Both are created in the lifespan (``app.main``) and are thread-safe: localize runs in
the thread pool.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from app.errors import Overloaded, RateLimited

__all__ = ["AdmissionGate", "RateLimiter"]

# Smoothing of the service-time estimate behind Retry-After: about the last 20 requests.
_EWMA_WEIGHT = 0.05


class AdmissionGate:
    """At most ``workers`` requests run and ``queue_depth`` wait; the rest get ``Overloaded``."""

    def __init__(self, workers: int, queue_depth: int, initial_service_s: float = 0.2) -> None:
        if workers < 1 or queue_depth < 0:
            raise ValueError("workers must be >= 1 and queue_depth >= 0")
        self.workers = workers
        self.queue_depth = queue_depth
        self._slots = threading.BoundedSemaphore(workers)
        self._lock = threading.Lock()
        self._admitted = 0
        self._running = 0
        self._service_s = initial_service_s
        self.shed = 0

    @property
    def admitted(self) -> int:
        """Requests running or waiting right now."""
        with self._lock:
            return self._admitted

    def retry_after_s(self) -> int:
        """Seconds until a full queue has drained at the recent service time (at least 1)."""
        with self._lock:
            backlog = self._admitted
            service_s = self._service_s
        return max(1, math.ceil(backlog * service_s / self.workers))

    @contextmanager
    def admit(self, timed: bool = True) -> Iterator[int]:
        """Hold a compute slot for the body of the ``with``; raises ``Overloaded`` when full.

        Yields the threads the request may use: ``workers`` divided by the requests
        computing once it has its slot (itself included), at least 1. ``timed=False``
        leaves the service time behind Retry-After alone: the coverage report's seconds
        of self-localization say nothing of how soon a photo's queue drains.
        """
        with self._lock:
            if self._admitted >= self.workers + self.queue_depth:
                self.shed += 1
                waiting = self._admitted - self.workers
                full = True
            else:
                self._admitted += 1
                full = False
        if full:
            retry = self.retry_after_s()
            raise Overloaded(
                f"the server is busy: {waiting} localize requests are already waiting "
                f"(WAYFINDER_MAX_QUEUE_DEPTH={self.queue_depth}); retry in {retry} s",
                retry_after_s=retry,
            )
        try:
            with self._slots:
                with self._lock:
                    self._running += 1
                    threads = max(1, self.workers // self._running)
                started = time.perf_counter()
                answered = False
                try:
                    yield threads
                    answered = True
                finally:
                    elapsed = time.perf_counter() - started
                    with self._lock:
                        self._running -= 1
                        # Only answers: a photo refused in a millisecond says nothing of how
                        # long the queue takes to drain, and many of them made Retry-After 1 s.
                        if answered and timed:
                            self._service_s += _EWMA_WEIGHT * (elapsed - self._service_s)
        finally:
            with self._lock:
                self._admitted -= 1


class RateLimiter:
    """A token bucket per client key: ``per_minute`` requests a minute, bursts up to ``burst``.

    Keys are client addresses; the table keeps the ``max_clients`` most recently seen,
    so a flood of spoofed sources costs bounded memory.
    """

    def __init__(
        self, per_minute: float, burst: int, max_clients: int = 10_000, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if per_minute <= 0 or burst < 1:
            raise ValueError("per_minute must be > 0 and burst >= 1")
        self.rate_per_s = per_minute / 60.0
        self.burst = float(burst)
        self.max_clients = max_clients
        self._clock = clock
        self._lock = threading.Lock()
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()

    def check(self, key: str) -> None:
        """Take one token for ``key``, or raise ``RateLimited`` with the wait until the next."""
        now = self._clock()
        with self._lock:
            tokens, last = self._buckets.pop(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - last) * self.rate_per_s)
            allowed = tokens >= 1.0
            if allowed:
                tokens -= 1.0
            self._buckets[key] = (tokens, now)
            while len(self._buckets) > self.max_clients:
                self._buckets.popitem(last=False)
        if not allowed:
            wait = max(1, math.ceil((1.0 - tokens) / self.rate_per_s))
            raise RateLimited(
                f"too many localize requests from this client (limit {self.rate_per_s * 60:g} a minute, "
                f"bursts of {self.burst:g}); retry in {wait} s",
                retry_after_s=wait,
            )
