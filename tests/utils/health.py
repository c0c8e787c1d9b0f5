"""Waiting for a started server's ``/health``, for the process harnesses of the tests and
the benches (httpx only: no app imports, so a load generator stays light)."""

from __future__ import annotations

import subprocess
import time

import httpx

__all__ = ["wait_for_health"]


def wait_for_health(
    url: str,
    process: subprocess.Popen | None = None,
    timeout_s: float = 60.0,
    interval_s: float = 0.1,
    request_timeout_s: float = 1.0,
) -> str | None:
    """Poll ``url``/health every ``interval_s`` until it answers 200: None then, else why not.

    Gives up at once, with the exit code, if ``process`` (the one serving ``url``) has
    exited, and after ``timeout_s`` with a time-out reason. A server still loading its
    indexes refuses connections, which count as not yet.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if process is not None and process.poll() is not None:
            return f"the server exited with code {process.returncode}"
        try:
            if httpx.get(f"{url}/health", timeout=request_timeout_s).status_code == 200:
                return None
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            return f"{url}/health did not answer 200 in {timeout_s:.0f} s"
        time.sleep(interval_s)
