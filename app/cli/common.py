"""What the commands and both back ends share: the one-line error, reading a file the
user named, the progress bar, and following a job to its end."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["CliError", "read_text", "progress_bar", "show_progress", "follow_job"]


class CliError(Exception):
    """A problem to report in one line and exit with status 2."""


def read_text(path: Path, what: str, encoding: str = "utf-8") -> str:
    """The text of the ``what`` file at ``path`` (newlines as written), or a ``CliError``
    naming the file when it cannot be read or is not UTF-8."""
    try:
        with path.open(encoding=encoding, newline="") as handle:
            return handle.read()
    except OSError as exc:
        raise CliError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise CliError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def progress_bar(total: int, unit: str, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, dynamic_ncols=True)


def show_progress(bar, fraction: float, message: str | None) -> None:
    """Put a job's ``fraction`` (0..1) and ``message`` on a bar of 100 %."""
    bar.n = round(100 * fraction)
    bar.set_postfix_str((message or "")[:60])
    bar.refresh()


def follow_job(fetch: Callable[[], dict[str, Any]], bar, name: str, poll_s: float) -> dict:
    """Poll ``fetch`` (a job as ``GET /v1/jobs/{id}`` shows it) every ``poll_s`` seconds onto
    ``bar``; the job's result when it succeeds, ``CliError`` naming it as ``name`` when it fails."""
    while True:
        job = fetch()
        show_progress(bar, job["progress"], job["message"])
        if job["state"] == "succeeded":
            return job["result"]
        if job["state"] == "failed":
            raise CliError(f"{name} failed: {job['error']}")
        time.sleep(poll_s)
