"""The server processes: ``wayfinder serve`` (HTTP) and ``wayfinder worker`` (jobs only)."""

from __future__ import annotations

import argparse
import logging
import os
import secrets

from app.cli.common import CliError
from app.cli.parser import PORT

__all__ = ["configure_serve", "run_serve", "configure_worker", "run_worker", "QueryFreeAccessLog", "log_config"]


class QueryFreeAccessLog(logging.Filter):
    """Drops the query string from uvicorn's access log lines: a token put in a URL
    (``?token=...``) must not be written to the log."""

    def filter(self, record: logging.LogRecord) -> bool:
        # uvicorn logs (client address, method, path with query, HTTP version, status).
        args = record.args
        if isinstance(args, tuple) and len(args) >= 3 and isinstance(args[2], str) and "?" in args[2]:
            record.args = (*args[:2], args[2].split("?", 1)[0], *args[3:])
        return True


def log_config() -> dict:
    """uvicorn's logging configuration with ``QueryFreeAccessLog`` on its access log."""
    import copy

    from uvicorn.config import LOGGING_CONFIG

    config = copy.deepcopy(LOGGING_CONFIG)
    config.setdefault("filters", {})["query_free"] = {"()": QueryFreeAccessLog}
    config["handlers"]["access"]["filters"] = ["query_free"]
    return config


def configure_serve(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    parser.add_argument("--port", type=PORT, default=8000, help="TCP port to listen on (0: any free port)")


def run_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from app.config import Settings
    from app.db import migrate_to_head

    settings = Settings()
    if not settings.admin_token:
        token = secrets.token_urlsafe(32)
        # The app's factory reads its settings from the environment, this token with them.
        os.environ["WAYFINDER_ADMIN_TOKEN"] = token
        print(f"WAYFINDER_ADMIN_TOKEN was not set; the admin token for this run is: {token}", flush=True)
    migrate_to_head(settings.database_url)
    # By name: the CLI imports no app.main (the layers in pyproject.toml), uvicorn does.
    uvicorn.run(
        "app.main:create_app",
        factory=True,
        host=args.host,
        port=args.port,
        log_level=settings.log_level,
        log_config=log_config(),
    )
    return 0


def configure_worker(parser: argparse.ArgumentParser) -> None:
    """No options: the database and the job timings come from WAYFINDER_* settings."""


def run_worker(args: argparse.Namespace) -> int:
    """Run queued jobs (trainings, walks) until SIGTERM or Ctrl-C, beside API servers
    started with WAYFINDER_RUN_JOBS=false (or as extra workers)."""
    import signal
    import threading

    from app.config import Settings
    from app.runtime import NotMigrated, open_job_process

    settings = Settings()
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        process = open_job_process(settings)
    except NotMigrated:
        raise CliError(
            "the database is not migrated to this version's head; start `wayfinder serve` once first"
        ) from None
    engine, runner = process.engine, process.job_runner(in_server=False)
    stopping = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopping.set())
    runner.start()
    print(f"wayfinder worker: running jobs from {engine.url.render_as_string(hide_password=True)}", flush=True)
    try:
        stopping.wait()
    finally:
        runner.stop()
        engine.dispose()
    return 0
