"""How long a replacement of the largest allowed graph (5,000 nodes, 20,000 edges) holds
the database's write lock, and what six at once get.

A uvicorn server in a thread serves a fresh SQLite file (or ``--database-url``). The
lock hold is measured from outside on SQLite: a probe connection takes the write lock
(``BEGIN IMMEDIATE``) back to back, and its longest wait is the longest hold by anyone
else. Usage::

    python -m bench.graph_lock [--runs 3] [--database-url URL] [--json PATH]
"""

from __future__ import annotations

import argparse
import multiprocessing
import sqlite3
import statistics
import tempfile
import time
from pathlib import Path

import httpx

from app.config import Settings
from app.db import migrate_to_head
from bench.common import add_json_argument, write_json
from tests.utils.graphs import largest_graph
from tests.utils.live import at_once_each, live_server

TOKEN = "bench-admin-token-0123456789"
HEADERS = {"Authorization": f"Bearer {TOKEN}"}


def _probe(path: str, stop, longest) -> None:
    connection = sqlite3.connect(path, timeout=120, isolation_level=None)
    while not stop.is_set():
        started = time.perf_counter()
        connection.execute("BEGIN IMMEDIATE")
        longest.value = max(longest.value, time.perf_counter() - started)
        connection.execute("COMMIT")
        time.sleep(0.002)
    connection.close()


class LockProbe:
    """Takes SQLite's write lock back to back from a process of its own (in the server's
    process its waits would count the GIL too); ``longest`` wait in s."""

    def __init__(self, path: str) -> None:
        self._stop, self._longest = multiprocessing.Event(), multiprocessing.Value("d", 0.0)
        self._process = multiprocessing.Process(target=_probe, args=(path, self._stop, self._longest), daemon=True)

    def __enter__(self) -> LockProbe:
        self._process.start()
        time.sleep(0.5)  # started before the request
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._process.join()

    @property
    def longest(self) -> float:
        return self._longest.value


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--database-url")
    add_json_argument(parser)
    args = parser.parse_args(argv)
    folder = tempfile.mkdtemp(prefix="graph-lock-")
    url = args.database_url or f"sqlite:///{Path(folder) / 'bench.db'}"
    migrate_to_head(url)
    sqlite_path = url.removeprefix("sqlite:///") if url.startswith("sqlite") else None
    graphs = [largest_graph(seed) for seed in range(args.runs + 7)]
    with live_server(Settings(database_url=url, admin_token=TOKEN, run_jobs=False)) as (base, _app):
        with httpx.Client(base_url=base, timeout=120) as client:
            building = client.post("/v1/buildings", json={"name": f"Lock {time.time()}"}, headers=HEADERS).json()["id"]
            path = f"/v1/buildings/{building}/graph"
            assert client.put(path, json=graphs[0], headers=HEADERS).status_code == 200
            times, holds = [], []
            for graph in graphs[1 : args.runs + 1]:
                probe = LockProbe(sqlite_path) if sqlite_path else None
                if probe:
                    probe.__enter__()
                started = time.perf_counter()
                response = client.put(path, json=graph, headers=HEADERS)
                times.append(time.perf_counter() - started)
                if probe:
                    probe.__exit__()
                    holds.append(probe.longest)
                assert response.status_code == 200, response.text
        print(f"one replacement: request {statistics.median(times) * 1000:.0f} ms (median of {len(times)})", end="")
        print(f", longest lock hold {statistics.median(holds) * 1000:.0f} ms" if holds else "")

        def put(graph: dict):
            def request(c: httpx.Client):
                started = time.perf_counter()
                response = c.put(path, json=graph, headers=HEADERS)
                return response, time.perf_counter() - started

            return request

        def create(c: httpx.Client):
            time.sleep(0.3)  # once the replacements hold or wait for the lock
            started = time.perf_counter()
            response = c.post("/v1/buildings", json={"name": f"Beside {time.time()}"}, headers=HEADERS)
            return response, time.perf_counter() - started

        started = time.perf_counter()
        answers = at_once_each(base, [put(g) for g in graphs[args.runs + 1 :]] + [create])
        total = time.perf_counter() - started
        for label, (response, seconds) in zip(["PUT"] * 6 + ["POST"], answers, strict=True):
            retry = response.headers.get("retry-after")
            print(f"  {label} {response.status_code} in {seconds:.2f} s" + (f" (Retry-After {retry})" if retry else ""))
        print(f"six replacements and a create at once: {total:.2f} s in all")
    write_json(
        args.json,
        "graph_lock",
        {
            "replacement_ms": statistics.median(times) * 1000,
            "lock_hold_ms": statistics.median(holds) * 1000 if holds else None,
            "at_once": [
                {"request": label, "status": response.status_code, "seconds": seconds}
                for label, (response, seconds) in zip(["PUT"] * 6 + ["POST"], answers, strict=True)
            ],
            "at_once_total_s": total,
        },
    )


if __name__ == "__main__":
    main()
