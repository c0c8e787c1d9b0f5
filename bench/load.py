"""Closed-loop load on a running server's localize endpoint, with real query photos.

For each client count, that many threads (one ``httpx.Client`` each) send localize requests
back to back for ``--duration`` seconds (or until ``--max-requests`` in all), with the
``split=query`` photos of a manifest (or ``--sequence N`` photos per request: the current
query frame and the N-1 before it in its walk). A 503 with ``Retry-After`` is counted as
shed, not as an error, and that client waits as long as it was told (as the phone app
does). Prints, per client count: requests/s, p50/p95/p99 latency of the answered
requests, errors, shed requests, and the server's resident memory (VmRSS at the start
and the end of the run, its growth, the highest seen, and VmHWM; the server is
``--server-pid`` or the process listening on the URL's port, found through /proc).
Before each client count, ``--warmup`` seconds of the same load are run and discarded, so
that the memory growth reported is that of a warm server (the first requests of a fresh
process fill caches, thread arenas and BLAS buffers). Loopback servers only. Not
a pass/fail test.

    python -m bench.load --url http://127.0.0.1:8000 --manifest ../shared/datasets/ie-tower-dev/manifest.csv \\
        --clients 1,4,8 --duration 30 [--token T] [--building ID] [--sequence N] [--server-pid PID] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

from bench.common import (
    add_json_argument,
    check_loopback,
    find_server_pid,
    memory_mb,
    query_payloads,
    table,
    wait_healthy,
    write_json,
)

MAX_DURATION_S = 600.0
MAX_CLIENTS = 32


# ---------------------------------------------------------------- server memory


class MemoryWatch:
    """Samples the server's VmRSS every ``interval`` s in a thread; ``peak`` is the highest."""

    def __init__(self, pid: int | None, interval: float = 0.25) -> None:
        self.pid, self.interval, self.peak = pid, interval, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, memory_mb(self.pid).get("VmRSS", 0.0))
            self._stop.wait(self.interval)

    def __enter__(self) -> MemoryWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, memory_mb(self.pid).get("VmRSS", 0.0))


# ---------------------------------------------------------------- load


@dataclass
class Run:
    clients: int
    seconds: float
    latencies_ms: list[float] = field(default_factory=list)
    errors: int = 0
    error_kinds: dict[str, int] = field(default_factory=dict)
    shed: int = 0
    retry_after_s: list[int] = field(default_factory=list)
    rss_start_mb: float | None = None
    rss_end_mb: float | None = None
    rss_peak_mb: float | None = None
    hwm_mb: float | None = None

    @property
    def requests(self) -> int:
        return len(self.latencies_ms) + self.errors + self.shed

    @property
    def rss_growth(self) -> float | None:
        if not self.rss_start_mb or self.rss_end_mb is None:
            return None
        return self.rss_end_mb / self.rss_start_mb - 1.0

    def percentile(self, q: float) -> float | None:
        return float(np.percentile(self.latencies_ms, q)) if self.latencies_ms else None

    @property
    def throughput(self) -> float:
        return len(self.latencies_ms) / self.seconds if self.seconds > 0 else 0.0


def run_load(
    url: str,
    building_id: int,
    payloads: list[list[tuple[str, bytes]]],
    clients: int,
    duration_s: float,
    max_requests: int,
    headers: dict[str, str],
    tests: str | None = None,
    server_pid: int | None = None,
    timeout_s: float = 60.0,
) -> Run:
    """``clients`` closed-loop threads for ``duration_s`` (at most ``max_requests`` in all)."""
    import httpx

    lock = threading.Lock()
    run = Run(clients, 0.0)
    counter = {"sent": 0}
    deadline = time.perf_counter() + duration_s
    path = f"/v1/buildings/{building_id}/localize"
    data = {"tests": tests} if tests else {}

    def worker(k: int) -> None:
        with httpx.Client(base_url=url, headers=headers, timeout=timeout_s) as http:
            i = k
            while time.perf_counter() < deadline:
                with lock:
                    if counter["sent"] >= max_requests:
                        return
                    counter["sent"] += 1
                files = [("images", (name, content, "image/jpeg")) for name, content in payloads[i % len(payloads)]]
                i += clients
                started = time.perf_counter()
                kind = None
                retry_after = None
                try:
                    response = http.post(path, files=files, data=data)
                    if response.status_code == 503 and response.headers.get("Retry-After", "").isdigit():
                        retry_after = int(response.headers["Retry-After"])
                    elif response.status_code != 200:
                        kind = f"HTTP {response.status_code}"
                except httpx.HTTPError as exc:
                    kind = type(exc).__name__
                elapsed = (time.perf_counter() - started) * 1000
                with lock:
                    if retry_after is not None:
                        run.shed += 1
                        run.retry_after_s.append(retry_after)
                    elif kind is None:
                        run.latencies_ms.append(elapsed)
                    else:
                        run.errors += 1
                        run.error_kinds[kind] = run.error_kinds.get(kind, 0) + 1
                if retry_after is not None:
                    time.sleep(max(0.0, min(float(retry_after), deadline - time.perf_counter())))

    run.rss_start_mb = memory_mb(server_pid).get("VmRSS")
    with MemoryWatch(server_pid) as watch:
        started = time.perf_counter()
        threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(clients)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(duration_s + timeout_s + 5)
        run.seconds = time.perf_counter() - started
    run.rss_peak_mb = watch.peak or None
    after = memory_mb(server_pid)
    run.rss_end_mb, run.hwm_mb = after.get("VmRSS"), after.get("VmHWM")
    return run


def pick_building(url: str, headers: dict[str, str]) -> int:
    """The first building whose index is ready (needs the admin token)."""
    import httpx

    response = httpx.get(f"{url}/v1/buildings", headers=headers, timeout=30)
    if response.status_code != 200:
        raise SystemExit(f"GET /v1/buildings: HTTP {response.status_code}; pass --building or an admin --token")
    for building in response.json()["buildings"]:
        if (building.get("index") or {}).get("state") == "ready":
            return int(building["id"])
    raise SystemExit("no trained building on the server; pass --building")


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def _mb(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", required=True, help="server base URL (loopback only)")
    parser.add_argument("--manifest", type=Path, required=True, help="manifest whose split=query rows are sent")
    parser.add_argument("--clients", default="1,4,8", help="comma-separated client counts (default 1,4,8)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per client count (default 30)")
    parser.add_argument("--max-requests", type=int, default=2000, help="cap per client count (default 2000)")
    parser.add_argument(
        "--token",
        default=os.environ.get("WAYFINDER_ADMIN_TOKEN"),
        help="bearer token (admin, or the client token when set; default $WAYFINDER_ADMIN_TOKEN)",
    )
    parser.add_argument("--building", type=int, help="building id (default: the first trained one)")
    parser.add_argument("--sequence", type=int, default=1, help="photos per request (default 1)")
    parser.add_argument("--tests", default=None, help="tests form field (default: the server's default)")
    parser.add_argument("--server-pid", type=int, help="server pid for memory (default: found from the port)")
    parser.add_argument(
        "--warmup", type=float, default=15.0, help="seconds of discarded load before each client count (default 15)"
    )
    add_json_argument(parser)
    args = parser.parse_args(argv)

    url = args.url.rstrip("/")
    check_loopback(url)
    counts = [int(c) for c in args.clients.split(",") if c.strip()]
    if not counts or any(c < 1 or c > MAX_CLIENTS for c in counts):
        raise SystemExit(f"--clients must be between 1 and {MAX_CLIENTS}")
    duration = min(max(args.duration, 1.0), MAX_DURATION_S)
    headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
    wait_healthy(url)
    building_id = args.building or pick_building(url, headers)
    payloads = query_payloads(args.manifest, args.sequence)
    if not payloads:
        raise SystemExit(f"{args.manifest}: no query photos")
    port = urlparse(url).port or 80
    pid = args.server_pid or find_server_pid(port)
    print(
        f"building {building_id}, {len(payloads)} requests' worth of photos ({args.sequence} per request), "
        f"server pid {pid if pid else 'unknown'}, {duration:.0f}s per client count",
        file=sys.stderr,
    )

    results: list[Run] = []
    for clients in counts:
        if args.warmup > 0:
            run_load(
                url,
                building_id,
                payloads,
                clients,
                min(args.warmup, MAX_DURATION_S),
                args.max_requests,
                headers,
                args.tests,
                pid,
            )
        run = run_load(url, building_id, payloads, clients, duration, args.max_requests, headers, args.tests, pid)
        results.append(run)
        print(f"  {clients} client(s): {run.requests} requests, {run.errors} errors", file=sys.stderr)
    base = results[0].throughput if results else 0.0
    rows = [
        [
            str(r.clients),
            str(r.requests),
            f"{r.throughput:.2f}",
            f"{r.throughput / base:.2f}x" if base else "-",
            _ms(r.percentile(50)),
            _ms(r.percentile(95)),
            _ms(r.percentile(99)),
            f"{r.errors}" + (f" ({', '.join(f'{k}: {v}' for k, v in r.error_kinds.items())})" if r.errors else ""),
            f"{r.shed}" + (f" (Retry-After {min(r.retry_after_s)}-{max(r.retry_after_s)} s)" if r.shed else ""),
            _mb(r.rss_start_mb),
            _mb(r.rss_end_mb),
            "-" if r.rss_growth is None else f"{100 * r.rss_growth:+.1f}%",
            _mb(r.rss_peak_mb),
            _mb(r.hwm_mb),
        ]
        for r in results
    ]
    print(
        table(
            rows,
            [
                "clients",
                "answered+shed",
                "req/s",
                f"vs {counts[0]}",
                "p50 ms",
                "p95 ms",
                "p99 ms",
                "errors",
                "shed (503)",
                "RSS start MB",
                "RSS end MB",
                "growth",
                "peak RSS MB",
                "VmHWM MB",
            ],
        )
    )
    write_json(
        args.json,
        "load",
        {
            "building": building_id,
            "photos_per_request": args.sequence,
            "seconds_per_client_count": duration,
            "server_pid": pid,
            "runs": [
                {
                    "clients": r.clients,
                    "requests": r.requests,
                    "answered": len(r.latencies_ms),
                    "requests_per_s": r.throughput,
                    "throughput_vs_first": r.throughput / base if base else None,
                    "p50_ms": r.percentile(50),
                    "p95_ms": r.percentile(95),
                    "p99_ms": r.percentile(99),
                    "errors": r.errors,
                    "error_kinds": r.error_kinds,
                    "shed": r.shed,
                    "retry_after_s": sorted(set(r.retry_after_s)),
                    "rss_start_mb": r.rss_start_mb,
                    "rss_end_mb": r.rss_end_mb,
                    "rss_growth": r.rss_growth,
                    "rss_peak_mb": r.rss_peak_mb,
                    "vmhwm_mb": r.hwm_mb,
                }
                for r in results
            ],
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
