"""A real uvicorn server in a background thread, for tests that need real HTTP and
real concurrency (several clients at once) against one in-process app; and
``LocalizeClients``, closed-loop localize clients for such tests and the benches."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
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
    server = uvicorn.Server(
        uvicorn.Config(
            app, host="127.0.0.1", port=port, log_level="warning", lifespan="on", timeout_graceful_shutdown=5
        )
    )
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


def at_once_each(url: str, requests: list[Callable[[httpx.Client], httpx.Response]]) -> list[httpx.Response]:
    """Each of ``requests`` from a thread with a client of its own, released together;
    their answers, in the order of ``requests``."""
    barrier = threading.Barrier(len(requests))
    answers: list[httpx.Response | None] = [None] * len(requests)

    def run(i: int) -> None:
        with httpx.Client(base_url=url, timeout=60) as client:
            barrier.wait()
            answers[i] = requests[i](client)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(requests))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert all(a is not None for a in answers), "a request got no answer"
    return answers  # type: ignore[return-value]


def at_once(url: str, n: int, request: Callable[[httpx.Client], httpx.Response]) -> list[httpx.Response]:
    """``request`` from ``n`` threads with a client each, released together; their answers."""
    return at_once_each(url, [request] * n)


class LocalizeClients:
    """One thread per URL in ``urls`` (repeat a URL for several clients on it), each with
    its own client, localizing back to back until the ``with`` block ends.

    ``answers[i]``: client i's ``(status, body)`` answers in order; a request that got no
    HTTP answer is ``(0, {"error": ...})``. ``seconds``: how long the clients ran.
    """

    def __init__(self, urls: list[str], building_id: int, photos: list[bytes]) -> None:
        self.answers: list[list[tuple[int, dict]]] = [[] for _ in urls]
        self.seconds = 0.0
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._run, args=(url, building_id, photos, i), daemon=True)
            for i, url in enumerate(urls)
        ]

    def _run(self, url: str, building_id: int, photos: list[bytes], i: int) -> None:
        with httpx.Client(base_url=url, timeout=60) as client:
            k = i
            while not self._stop.is_set():
                photo = photos[k % len(photos)]
                k += 1
                try:
                    response = client.post(
                        f"/v1/buildings/{building_id}/localize", files={"image": ("q.jpg", photo, "image/jpeg")}
                    )
                except httpx.HTTPError as exc:
                    self.answers[i].append((0, {"error": repr(exc)}))
                    continue
                is_json = response.headers.get("content-type", "").startswith("application/json")
                self.answers[i].append((response.status_code, response.json() if is_json else {"raw": response.text}))

    def all_answers(self) -> list[tuple[int, dict]]:
        return [answer for answers in self.answers for answer in answers]

    def __enter__(self) -> LocalizeClients:
        self._started = time.perf_counter()
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(60)
        self.seconds = time.perf_counter() - self._started
