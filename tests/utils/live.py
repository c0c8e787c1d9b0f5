"""A real uvicorn server in a background thread, for tests that need real HTTP and
real concurrency (several clients at once) against one in-process app."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import httpx
import uvicorn

from app.config import Settings
from app.main import create_app


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextmanager
def live_server(settings: Settings, timeout_s: float = 30.0) -> Iterator[tuple[str, object]]:
    """Serve ``create_app(settings)`` on 127.0.0.1; yields (base URL, the app)."""
    app = create_app(settings)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="on", timeout_graceful_shutdown=5))
    thread = threading.Thread(target=server.run, name="live-server", daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the live server did not start")
        time.sleep(0.02)
    try:
        httpx.get(f"{url}/health", timeout=5).raise_for_status()
        yield url, app
    finally:
        server.should_exit = True
        thread.join(timeout_s)
