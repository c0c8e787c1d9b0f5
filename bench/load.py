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

    python bench/load.py --url http://127.0.0.1:8000 --manifest ../shared/datasets/ie-tower-dev/manifest.csv \\
        --clients 1,4,8 --duration 30 [--token T] [--building ID] [--sequence N] [--server-pid PID]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LOOPBACK = {"127.0.0.1", "localhost", "::1", "[::1]"}
MAX_PHOTOS = 200  # photos held in memory
MAX_DURATION_S = 600.0
MAX_CLIENTS = 32


# ---------------------------------------------------------------- server process and memory


def _listening_inodes(port: int) -> set[str]:
    inodes: set[str] = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) > 9 and parts[3] == "0A" and int(parts[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(parts[9])
    return inodes


def find_server_pid(port: int) -> int | None:
    """The pid of the process listening on ``port`` (needs to be able to read its /proc/<pid>/fd)."""
    inodes = _listening_inodes(port)
    if not inodes:
        return None
    targets = {f"socket:[{inode}]" for inode in inodes}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            for fd in (entry / "fd").iterdir():
                if os.readlink(fd) in targets:
                    return int(entry.name)
        except OSError:
            continue
    return None


def memory_mb(pid: int | None) -> dict[str, float]:
    """``{"VmRSS": MB, "VmHWM": MB}`` of ``pid`` (empty when unreadable)."""
    if pid is None:
        return {}
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return {}
    out = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024.0
    return out


def cpu_seconds(pid: int | None) -> float | None:
    """User plus system CPU time ``pid`` has used so far, in s (None when unreadable)."""
    if pid is None:
        return None
    try:
        # The command name in field 2 may hold spaces; the counters follow its ")".
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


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


# ---------------------------------------------------------------- photos


def query_payloads(manifest: Path, sequence: int = 1, limit: int = MAX_PHOTOS) -> list[list[tuple[str, bytes]]]:
    """Requests' files: ``[(name, bytes), ...]`` current first, from the query rows."""
    from app.evaluation.manifest import read_manifest
    from app.evaluation.protocols import stride_split

    rows = read_manifest(manifest)
    try:
        questions = stride_split(rows, sequence=sequence).questions
    except ValueError:  # no walk/frame columns: consecutive query rows stand in for a walk
        queries = [row for row in rows if row.split == "query"]
        questions = [_single(row) for row in queries]
        questions = [type(q)([*reversed(queries[max(0, i - sequence + 1) : i + 1])]) for i, q in enumerate(questions)]
    if not questions:  # a manifest without a split: every row is a question
        questions = [_single(row) for row in rows]
    if sequence > 1:
        full = [q for q in questions if len(q.rows) == sequence]
        questions = full or questions
    step = max(1, len(questions) // limit)
    chosen = questions[::step][:limit]
    cache: dict[Path, bytes] = {}
    return [[(row.path.name, cache.setdefault(row.path, row.path.read_bytes())) for row in q.rows] for q in chosen]


def _single(row):
    from app.evaluation.protocols import Question

    return Question([row])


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


def check_loopback(url: str) -> None:
    host = urlparse(url).hostname or ""
    if host not in LOOPBACK and not host.startswith("127."):
        raise SystemExit(f"refusing {url}: this benchmark only targets a server on this machine (loopback)")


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


def wait_healthy(url: str, server: subprocess.Popen | None = None, timeout_s: float = 60.0) -> None:
    """Wait until ``/health`` answers 200 (a server that is still loading its indexes);
    give up at once if ``server``, the process serving ``url``, has exited."""
    from tests.utils.health import wait_for_health

    failure = wait_for_health(url, server, timeout_s, interval_s=0.5, request_timeout_s=2.0)
    if failure is not None:
        raise SystemExit(failure)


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


def table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(x)) for x in column) for column in zip(header, *rows, strict=True)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(str(x).rjust(w) for x, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join(lines)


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
    return 0


if __name__ == "__main__":
    sys.exit(main())
