"""AdmissionGate and RateLimiter, with threads and a hand-driven clock."""

from __future__ import annotations

import threading

import pytest

from app.api.admission import AdmissionGate, RateLimiter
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


def test_an_untimed_request_leaves_the_service_time_alone():
    """The coverage report is admitted untimed: its seconds of work must not tell phones to
    wait, and its speed must not tell them to hurry. Timed answers do move the estimate."""
    untimed = AdmissionGate(workers=1, queue_depth=10, initial_service_s=1.5)
    timed = AdmissionGate(workers=1, queue_depth=10, initial_service_s=1.5)
    for _ in range(60):
        with untimed.admit(timed=False), timed.admit():
            pass
    untimed._admitted = timed._admitted = 2
    assert (untimed.retry_after_s(), timed.retry_after_s()) == (3, 1)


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


def test_retry_after_rounds_up() -> None:
    # A backlog of 4 at 1 s over 3 workers drains in 1.33 s: told 1 s, the phones come back
    # before a slot is free and are shed again.
    gate = AdmissionGate(workers=3, queue_depth=10, initial_service_s=1.0)
    gate._admitted = 4
    assert gate.retry_after_s() == 2


def test_retry_after_learns_the_recent_service_time() -> None:
    # Twenty answers that take no time pull a 100 s estimate down by 0.95 ** 20 (the last ~20
    # requests): 35.8 s, so a backlog of one is told 36 s, not the stale 100 s.
    gate = AdmissionGate(workers=1, queue_depth=10, initial_service_s=100.0)
    for _ in range(20):
        with gate.admit():
            pass
    gate._admitted = 1
    assert gate.retry_after_s() == 36


def test_rate_limiter_bursts_no_more_than_burst_after_idling() -> None:
    # A client idle for a long time gets its burst back, not every token of the idle time.
    now = [0.0]
    limiter = RateLimiter(per_minute=60, burst=2, clock=lambda: now[0])
    limiter.check("a")
    limiter.check("a")
    now[0] += 100.0
    limiter.check("a")
    limiter.check("a")
    with pytest.raises(RateLimited):
        limiter.check("a")


def test_rate_limiter_remembers_exactly_max_clients() -> None:
    # With room for three clients, the third arrival must not push out the first.
    limiter = RateLimiter(per_minute=1, burst=1, max_clients=3, clock=lambda: 0.0)
    for key in "abc":
        limiter.check(key)
    with pytest.raises(RateLimited):
        limiter.check("a")


def test_rate_limited_retry_after_counts_the_partial_token() -> None:
    # 7 a minute: an empty bucket needs 60/7 = 8.6 s for a token, so 9 s (rounded up); 4 s
    # later 0.47 of it has come back and the rest needs 4.6 s, so 5 s, not 9 s again.
    now = [0.0]
    limiter = RateLimiter(per_minute=7, burst=1, clock=lambda: now[0])
    limiter.check("a")
    with pytest.raises(RateLimited) as empty:
        limiter.check("a")
    assert empty.value.retry_after_s == 9
    now[0] += 4.0
    with pytest.raises(RateLimited) as partial:
        limiter.check("a")
    assert partial.value.retry_after_s == 5
