"""Background jobs: rows in ``jobs`` and one in-process worker thread that runs them.

A job is created in the caller's transaction (state ``queued``) and the runner is
woken after that transaction commits; the runner also polls, so a wake-up lost
to a crash costs at most ``poll_s``. Each state change and progress report is
its own short transaction. On start, jobs a dead process left ``running`` are
marked failed and jobs still ``queued`` run.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Select, and_, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import ON_COMMIT, rowcount, session_scope
from app.errors import Conflict, NotFound, StorageUnavailable, WayfinderError
from app.models import Job, utcnow
from app.services.serving import IndexRegistry

__all__ = [
    "JobContext",
    "JobSpec",
    "Progress",
    "Handler",
    "JobRunner",
    "claim_candidates",
    "stamp_heartbeat",
    "heartbeat",
    "create_job",
    "make_runner",
    "job_handlers",
    "get_job",
    "active_job",
    "INTERRUPTED",
]

log = logging.getLogger(__name__)

INTERRUPTED = "interrupted: the server restarted during the job"

#: ``progress(fraction 0..1, message)``
Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class JobContext:
    """What a job handler may use."""

    session_factory: sessionmaker[Session]
    settings: Settings
    registry: IndexRegistry


@dataclass(frozen=True)
class JobSpec:
    """A claimed job. ``started_at`` identifies this run of row ``id``: a job re-queued
    and claimed again (its first worker taken for dead) is another run, and the first
    must not write its end over it. (SQLite also handed a deleted newest row's id out
    again before migration 0005.)"""

    id: int
    kind: str
    building_id: int | None
    params: dict[str, Any] = field(default_factory=dict)
    started_at: datetime | None = None


#: A handler returns the job's ``result`` (JSON-able) or raises.
Handler = Callable[[JobContext, JobSpec, Progress], dict[str, Any]]


def make_runner(
    session_factory: sessionmaker[Session],
    context: JobContext,
    handlers: dict[str, Handler],
    settings: Settings,
    in_server: bool,
) -> JobRunner:
    """The runner for ``settings``. Only a server on SQLite fails jobs left running at
    start: there it is the only process that runs jobs (``wayfinder worker`` processes,
    or a PostgreSQL deployment, rely on the heartbeat instead)."""
    return JobRunner(
        session_factory,
        context,
        handlers,
        heartbeat_s=settings.job_heartbeat_s,
        stale_s=settings.job_stale_s,
        fail_running_at_start=in_server and settings.database_url.startswith("sqlite"),
        sweeps=periodic_sweeps(),
    )


def job_handlers() -> dict[str, Handler]:
    """The job kinds and their handlers, for the server's runner, ``wayfinder worker`` and
    the CLI's local walk."""
    # Imported here: training and the walk modules import this module for JobContext and JobSpec.
    from app.services.training import TRAIN, run_train_job
    from app.services.walk_job import run_walk_job
    from app.services.walks import WALK

    return {TRAIN: run_train_job, WALK: run_walk_job}


def periodic_sweeps() -> tuple[Callable[[Session], int], ...]:
    """What every runner deletes now and then, each in its own transaction: the expired journeys."""
    # Imported here: journeys reach this module through localization and images.
    from app.services.journeys import delete_expired

    return (delete_expired,)


def create_job(
    session: Session, kind: str, building_id: int | None, params: dict[str, Any], runner: JobRunner | None = None
) -> Job:
    """Queue a job in ``session``'s transaction; ``runner`` is woken once it commits.

    Raises ``Conflict`` when the building already has a queued or running job of
    ``kind`` (the partial unique index ``ix_jobs_one_active`` decides races).
    """
    job = Job(kind=kind, building_id=building_id, params=params, state="queued", progress=0.0, message="queued")
    session.add(job)
    try:
        session.flush()
    except IntegrityError as exc:  # the caller's unit of work rolls back on the way out
        raise Conflict(f"building {building_id} already has a {kind} job queued or running") from exc
    if runner is not None:
        session.info.setdefault(ON_COMMIT, []).append(runner.notify)
    return job


def get_job(session: Session, job_id: int) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise NotFound(f"job {job_id} does not exist")
    return job


def active_job(session: Session, building_id: int, kind: str) -> Job | None:
    """The queued or running job of ``kind`` for the building, if any."""
    return session.scalar(
        select(Job).where(Job.building_id == building_id, Job.kind == kind, Job.state.in_(("queued", "running")))
    )


def stamp_heartbeat(
    session_factory: sessionmaker[Session], job_id: int, started_at: datetime | None, **values: Any
) -> None:
    """Record that the run of ``job_id`` that started at ``started_at`` is alive (and
    ``values``, e.g. its progress); a run that another process took over is left alone."""
    with session_scope(session_factory) as session:
        session.execute(
            update(Job).where(Job.id == job_id, Job.started_at == started_at).values(heartbeat_at=utcnow(), **values)
        )


#: Seconds before a heartbeat the database refused is first tried again.
HEARTBEAT_RETRY_S = 0.5


@contextmanager
def heartbeat(
    session_factory: sessionmaker[Session], job_id: int, started_at: datetime | None, every_s: float
) -> Iterator[None]:
    """Stamp the job's heartbeat every ``every_s`` from a thread while the block runs, so
    that no runner takes the job for one whose worker died (``JobRunner``'s stale check)."""
    done = threading.Event()

    def beat() -> None:
        wait = every_s
        while not done.wait(wait):
            try:
                stamp_heartbeat(session_factory, job_id, started_at)
                wait = every_s
            except Exception as exc:  # a missed beat only risks a re-queue, never the job
                log.warning("job %s: heartbeat not recorded: %s", job_id, exc)
                # Soon, not a whole interval later (a busy database is busy for moments), then
                # backing off to the interval (an unavailable one would fill the log).
                wait = min(every_s, HEARTBEAT_RETRY_S if wait >= every_s else 2 * wait)

    thread = threading.Thread(target=beat, name=f"wayfinder-job-{job_id}-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join(every_s + 5)


def claim_candidates(limit: int = 5) -> Select:
    """The oldest queued jobs, read ``FOR UPDATE SKIP LOCKED`` (PostgreSQL; SQLite renders
    no locking clause): rows another runner is claiming right now are passed over."""
    return select(Job).where(Job.state == "queued").order_by(Job.id).limit(limit).with_for_update(skip_locked=True)


class JobRunner:
    """One worker thread executing queued jobs in creation order.

    While a job runs, a heartbeat thread stamps ``heartbeat_at`` every ``heartbeat_s``.
    Every runner re-queues jobs whose heartbeat is older than ``stale_s`` (their worker
    died: several runners, in ``wayfinder serve`` or ``wayfinder worker`` processes, may
    share the database), up to ``max_attempts`` runs, after which the job fails. With
    ``fail_running_at_start`` (one process on SQLite, the default deployment) a
    starting runner fails every job left ``running`` at once instead: no other process
    can be running them.
    """

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        context: JobContext,
        handlers: dict[str, Handler],
        poll_s: float = 1.0,
        heartbeat_s: float = 5.0,
        stale_s: float = 60.0,
        fail_running_at_start: bool = True,
        max_attempts: int = 3,
        sweeps: tuple[Callable[[Session], int], ...] = (),
        sweep_s: float = 60.0,
    ) -> None:
        self._session_factory = session_factory
        self._context = context
        self._handlers = dict(handlers)
        self._poll_s = poll_s
        self._heartbeat_s = heartbeat_s
        self._stale_s = stale_s
        self._fail_running_at_start = fail_running_at_start
        self._max_attempts = max_attempts
        self._sweeps = sweeps
        self._sweep_s = sweep_s
        self._swept_at = -math.inf
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        #: job id -> the final column values ``_finish`` could not write (storage trouble).
        self._unrecorded: dict[tuple[int, datetime | None], dict[str, Any]] = {}

    def start(self) -> None:
        if self._fail_running_at_start:
            self.recover()
        self._thread = threading.Thread(target=self._loop, name="wayfinder-jobs", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask the worker to stop after its current job; a job still running after
        ``timeout_s`` is left ``running`` and marked interrupted at the next start."""
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def notify(self) -> None:
        self._wake.set()

    def recover(self) -> int:
        """Mark jobs left ``running`` by a dead process as failed; returns how many.

        On a database that cannot be written (read-only, full) this logs and returns 0:
        the server must still start and answer reads; the jobs are recovered at the next
        start on writable storage.
        """
        try:
            with session_scope(self._session_factory) as session:
                return rowcount(
                    session,
                    update(Job)
                    .where(Job.state == "running")
                    .values(state="failed", error=INTERRUPTED, message=INTERRUPTED, finished_at=utcnow()),
                )
        except StorageUnavailable as exc:
            log.warning("could not mark interrupted jobs as failed: %s", exc.detail)
            return 0

    def _loop(self) -> None:
        while not self._stopping.is_set():
            try:
                self._record_unrecorded()
                self.requeue_stale()
                self.sweep()
                spec = self._claim_next()
            except Exception:  # database trouble: log, wait, retry
                log.exception("could not claim the next job")
                spec = None
            if spec is None:
                self._wake.wait(self._poll_s)
                self._wake.clear()
                continue
            try:
                self._run(spec)
            except Exception:  # the worker thread must outlive any one job
                log.exception("job %s (%s): the runner failed around it", spec.id, spec.kind)

    def sweep(self, force: bool = False) -> int:
        """Run the periodic sweeps, at most once every ``sweep_s`` unless ``force``; returns
        how many rows they deleted."""
        now = time.monotonic()
        if not force and now - self._swept_at < self._sweep_s:
            return 0
        self._swept_at = now
        deleted = 0
        for sweep in self._sweeps:
            with session_scope(self._session_factory) as session:
                deleted += sweep(session)
        return deleted

    def requeue_stale(self) -> int:
        """Jobs ``running`` without a heartbeat for ``stale_s``: queued again (or failed
        after ``max_attempts`` runs). Returns how many were re-queued or failed."""
        cutoff = utcnow() - timedelta(seconds=self._stale_s)
        changed = 0
        with session_scope(self._session_factory) as session:
            stale = session.execute(
                select(Job.id, Job.started_at, Job.params).where(
                    Job.state == "running",
                    or_(
                        Job.heartbeat_at < cutoff,
                        # Never beat at all (claimed by a release without heartbeats, or died at once).
                        and_(Job.heartbeat_at.is_(None), or_(Job.started_at.is_(None), Job.started_at < cutoff)),
                    ),
                )
            ).all()
            for job_id, started_at, params in stale:
                params = dict(params or {})
                attempts = int(params.get("attempts", 1))
                if attempts >= self._max_attempts:
                    values: dict[str, Any] = {
                        "state": "failed",
                        "finished_at": utcnow(),
                        "error": f"{INTERRUPTED} {attempts} times (no heartbeat for {self._stale_s:g} s)",
                        "message": "failed",
                    }
                else:
                    params["attempts"] = attempts + 1
                    values = {
                        "state": "queued",
                        "started_at": None,
                        "heartbeat_at": None,
                        "params": params,
                        "message": f"re-queued: its worker stopped (no heartbeat for {self._stale_s:g} s)",
                    }
                # Only the run that went stale: its worker may come back and claim nothing.
                changed += (
                    rowcount(
                        session,
                        update(Job)
                        .where(Job.id == job_id, Job.state == "running", Job.started_at == started_at)
                        .values(**values)
                        .execution_options(synchronize_session=False),
                    )
                    or 0
                )
        if changed:
            log.warning("%d stale job(s) re-queued or failed", changed)
            self._wake.set()
        return changed

    def _claim_next(self) -> JobSpec | None:
        """The oldest queued job, now ``running`` for this runner, or None.

        On PostgreSQL the candidates are read ``FOR UPDATE SKIP LOCKED``, so runners
        claiming at the same moment take different jobs instead of queueing on one row
        (SQLite has no row locks; SQLAlchemy leaves the clause out there). Either way the
        claim itself is a conditional UPDATE (``WHERE state = 'queued'``): when several
        processes share the database, exactly one of them gets each job."""
        with session_scope(self._session_factory) as session:
            for job in session.scalars(claim_candidates()):
                spec = self._claim(session, job)
                if spec is not None:
                    return spec
            return None

    def _claim(self, session: Session, job: Job) -> JobSpec | None:
        """``job``, now ``running`` for this runner, or None when another runner claimed it first."""
        now = utcnow()
        claimed = rowcount(
            session,
            update(Job)
            .where(Job.id == job.id, Job.state == "queued")
            .values(state="running", started_at=now, heartbeat_at=now, message="started")
            .execution_options(synchronize_session=False),
        )
        return JobSpec(job.id, job.kind, job.building_id, dict(job.params or {}), now) if claimed == 1 else None

    def run_job(self, job_id: int) -> bool:
        """Claim the queued job ``job_id`` and run it in the calling thread, as the worker
        thread would (the CLI's local mode). False when another runner claimed it first."""
        with session_scope(self._session_factory) as session:
            spec = self._claim(session, get_job(session, job_id))
        if spec is None:
            return False
        self._run(spec)
        return True

    def _update(self, job_id: int, started_at: datetime | None, **values: Any) -> None:
        stamp_heartbeat(self._session_factory, job_id, started_at, **values)

    def _progress_for(self, spec: JobSpec) -> Progress:
        last: dict[str, Any] = {"fraction": -1.0, "message": None, "at": 0.0}

        def report(fraction: float, message: str) -> None:
            fraction = min(1.0, max(0.0, float(fraction)))
            now = time.monotonic()
            if message == last["message"] and fraction - last["fraction"] < 0.01 and now - last["at"] < 1.0:
                return
            last.update(fraction=fraction, message=message, at=now)
            try:
                self._update(spec.id, spec.started_at, progress=fraction, message=message)
            except StorageUnavailable as exc:
                # Progress is only a report: a full or read-only disk must not abort the
                # work by itself. The job's own writes meet the same error and fail it.
                log.warning("job %s: progress not recorded: %s", spec.id, exc.detail)

        return report

    def _run(self, spec: JobSpec) -> None:
        handler = self._handlers.get(spec.kind)
        with heartbeat(self._session_factory, spec.id, spec.started_at, self._heartbeat_s):
            self._execute(handler, spec)

    def _execute(self, handler: Handler | None, spec: JobSpec) -> None:
        try:
            if handler is None:
                raise WayfinderError(f"unknown job kind {spec.kind!r}")
            result = handler(self._context, spec, self._progress_for(spec))
        except WayfinderError as exc:
            log.warning("job %s (%s) failed: %s", spec.id, spec.kind, exc.detail)
            self._finish(spec, "failed", error=exc.detail)
        except Exception as exc:
            log.exception("job %s (%s) failed", spec.id, spec.kind)
            self._finish(spec, "failed", error=f"{type(exc).__name__}: {exc}")
        else:
            self._finish(spec, "succeeded", result=result)

    def _finish(self, spec: JobSpec, state: str, error: str | None = None, result: dict | None = None) -> None:
        job_id = spec.id
        message = "done" if state == "succeeded" else "failed"
        values: dict[str, Any] = {"state": state, "error": error, "message": message, "finished_at": utcnow()}
        if state == "succeeded":
            values.update(progress=1.0, result=result)
        try:
            self._update(job_id, spec.started_at, **values)
        except StorageUnavailable as exc:
            # The disk that failed the job may refuse this row too. Keep the end and write
            # it on a later tick, so the job does not stay "running" (blocking the next
            # training of the building) once space or write access comes back.
            log.error("could not record the end of job %s (%s) yet: %s", job_id, state, exc.detail)
            self._unrecorded[(job_id, spec.started_at)] = values
        except Exception:
            log.exception("could not record the end of job %s", job_id)

    def _record_unrecorded(self) -> None:
        for (job_id, started_at), values in list(self._unrecorded.items()):
            try:
                self._update(job_id, started_at, **values)
            except StorageUnavailable:
                return  # still failing: try again on the next tick
            except Exception:  # anything else will not heal by retrying
                log.exception("could not record the end of job %s", job_id)
            del self._unrecorded[(job_id, started_at)]
            log.info("recorded the end of job %s (%s)", job_id, values["state"])
