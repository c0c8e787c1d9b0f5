"""AdmissionGate and RateLimiter, with threads and a hand-driven clock."""

from __future__ import annotations

import threading

import pytest

from app.admission import AdmissionGate, RateLimiter
from app.errors import Overloaded, RateLimited


def test_gate_admits_workers_plus_queue_then_sheds():
    gate = AdmissionGate(workers=2, queue_depth=3)
    release = threading.Event()
    inside = threading.Semaphore(0)
    outcomes: list[str] = []
    lock = threading.Lock()

    def request() -> None:
        try:
            with gate.admit():
                inside.release()
                release.wait(10)
            outcome = "ok"
        except Overloaded as exc:
            outcome = f"shed:{exc.retry_after_s}"
        with lock:
            outcomes.append(outcome)

    holders = [threading.Thread(target=request) for _ in range(5)]
    for thread in holders:
        thread.start()
    inside.acquire(timeout=5)
    inside.acquire(timeout=5)  # both workers busy, three more waiting
    deadline = threading.Event()
    while gate.admitted < 5 and not deadline.wait(0.01):
        pass
    assert gate.admitted == 5
    with pytest.raises(Overloaded) as refused:
        with gate.admit():
            pass
    assert refused.value.retry_after_s >= 1 and "3 localize requests are already waiting" in refused.value.detail
    release.set()
    for thread in holders:
        thread.join(10)
    assert outcomes == ["ok"] * 5 and gate.admitted == 0 and gate.shed == 1
    with gate.admit():  # free again
        assert gate.admitted == 1


def test_gate_releases_its_slot_when_the_work_raises():
    gate = AdmissionGate(workers=1, queue_depth=0)
    with pytest.raises(ValueError):
        with gate.admit():
            raise ValueError("boom")
    with gate.admit():
        assert gate.admitted == 1


def test_a_request_computing_alone_gets_every_thread_and_shares_them_otherwise():
    gate = AdmissionGate(workers=4, queue_depth=2)
    with gate.admit() as alone:
        with gate.admit() as second:
            with gate.admit() as third:
                shares = (alone, second, third)
    assert shares == (4, 2, 1)  # 4 // 1, 4 // 2, 4 // 3
    with gate.admit() as again:  # the others are done
        assert again == 4
    pair = AdmissionGate(workers=2, queue_depth=0)
    with pair.admit() as first, pair.admit() as other:
        assert (first, other) == (2, 1)
    with pytest.raises(ValueError):
        with pair.admit():
            raise ValueError("boom")
    with pair.admit() as after_a_failure:
        assert after_a_failure == 2


def test_retry_after_follows_the_backlog_and_service_time():
    gate = AdmissionGate(workers=2, queue_depth=10, initial_service_s=1.5)
    assert gate.retry_after_s() == 1  # nothing admitted: the minimum
    gate._admitted = 8  # a backlog of 8 at 1.5 s over 2 workers drains in 6 s
    assert gate.retry_after_s() == 6


def test_requests_that_fail_inside_the_gate_leave_the_service_time_alone():
    gate = AdmissionGate(workers=1, queue_depth=10, initial_service_s=1.5)
    for _ in range(60):
        with pytest.raises(ValueError), gate.admit():
            raise ValueError("a corrupt photo, refused at once")
    gate._admitted = 2
    assert gate.retry_after_s() == 3  # 2 x 1.5 s on one worker, not the 1 s of the failures


def test_rate_limiter_refills_with_time_and_keys_are_separate():
    now = [100.0]
    limiter = RateLimiter(per_minute=60, burst=2, clock=lambda: now[0])
    limiter.check("a")
    limiter.check("a")
    with pytest.raises(RateLimited) as limited:
        limiter.check("a")
    assert limited.value.status_code == 429 and limited.value.retry_after_s == 1
    limiter.check("b")  # another client has its own bucket
    now[0] += 1.0  # one token back after a second at 60 a minute
    limiter.check("a")
    with pytest.raises(RateLimited):
        limiter.check("a")


def test_rate_limiter_forgets_the_oldest_clients_beyond_its_bound():
    limiter = RateLimiter(per_minute=1, burst=1, max_clients=3, clock=lambda: 0.0)
    for key in "abcd":
        limiter.check(key)
    limiter.check("a")  # "a" was evicted, so it starts with a full bucket again
    with pytest.raises(RateLimited):
        limiter.check("d")
