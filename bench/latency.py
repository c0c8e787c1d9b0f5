"""Localize latency over HTTP against the speed targets of the localization issue.

Targets a running server (``--url``) or starts one (``wayfinder serve``) on a SQLite file
(``--db``), first importing and training the whole dataset (``wayfinder import --train``,
all 1528 ie-tower-dev images) when that file has no trained building of that name. Then
measures, with every test on unless ``--tests`` says otherwise:

1. 1280x720 JPEG, one client: p50 and p95;
2. 4032x3024 JPEG (a real frame upscaled with ``cv2.resize``, JPEG quality 90): p50;
3. a 3-image sequence against a single image (p50 ratio);
4. 4 concurrent clients against 1: throughput ratio and errors, the server's CPU time per
   request in both (from ``/proc``, when the server is local), and the highest ratio those
   allow on this machine's cores;
5. ``/health`` latency while 3 localize requests are in flight (max and p95);

and, for the 1280x720 requests, the p50 and p95 of each stage the server reports in its
answers' ``timings_ms`` (decode, features, rank, homography, ...).

Prints a table beside the targets; never asserts timings. Loopback only.

    python -m bench.latency [--url URL --token T --building ID] [--db PATH] [--port 8765] [--map-split gallery]
        [--json PATH]

The issue's index holds all 1528 images, so each query frame is also in the map and
verifies strongly. ``--map-split gallery`` maps only the gallery rows (1262), so the
query frames are new photos, as in ``wayfinder eval --protocol stride``.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from bench.common import (
    add_json_argument,
    add_server_arguments,
    building_id_of,
    cpu_seconds,
    find_server_pid,
    fmt,
    memory_mb,
    open_server,
    pct,
    query_payloads,
    stop_server,
    table,
    write_json,
)
from bench.load import run_load


def upscaled(payload: bytes, size: tuple[int, int] = (4032, 3024), quality: int = 90) -> bytes:
    import cv2

    image = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
    big = cv2.resize(image, size, interpolation=cv2.INTER_CUBIC)
    ok, buffer = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buffer.tobytes()


def frame_size(payload: bytes) -> str:
    import cv2

    image = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_GRAYSCALE)
    return "?" if image is None else f"{image.shape[1]}x{image.shape[0]}"


def timed_requests(
    url: str,
    building_id: int,
    payloads: list,
    n: int,
    headers: dict[str, str],
    tests: str | None,
    stages: dict[str, list[float]] | None = None,
    keep_going: Callable[[], bool] | None = None,
) -> tuple[list[float], int]:
    """``n`` sequential localize requests on one connection; (latencies in ms of the 200s,
    errors). ``stages``, when given, collects each answer's own ``timings_ms``, stage by
    stage. ``keep_going``, when given, is asked before each request, and the requests stop
    when it says no (``n`` is then ignored)."""
    import httpx

    latencies, errors = [], 0
    data = {"tests": tests} if tests else {}
    with httpx.Client(base_url=url, headers=headers, timeout=120) as http:
        for i in itertools.count() if keep_going is not None else range(n):
            if keep_going is not None and not keep_going():
                break
            files = [("images", (name, content, "image/jpeg")) for name, content in payloads[i % len(payloads)]]
            started = time.perf_counter()
            try:
                response = http.post(f"/v1/buildings/{building_id}/localize", files=files, data=data)
                ok = response.status_code == 200
            except httpx.HTTPError:
                ok = False
            if ok:
                latencies.append((time.perf_counter() - started) * 1000)
                if stages is not None:
                    for stage, ms in response.json().get("timings_ms", {}).items():
                        stages.setdefault(stage, []).append(float(ms))
            else:
                errors += 1
    return latencies, errors


def health_under_load(
    url: str,
    building_id: int,
    payloads: list,
    headers: dict[str, str],
    tests: str | None,
    in_flight: int = 3,
    seconds: float = 8.0,
) -> tuple[list[float], int]:
    """/health latencies (ms) polled every 50 ms while ``in_flight`` clients localize."""
    import httpx

    result: dict[str, object] = {}

    def load() -> None:
        result["run"] = run_load(url, building_id, payloads, in_flight, seconds, 10_000, headers, tests)

    thread = threading.Thread(target=load, daemon=True)
    thread.start()
    time.sleep(1.0)  # let the requests get going
    latencies = []
    with httpx.Client(base_url=url, timeout=10) as http:
        deadline = time.perf_counter() + seconds - 1.5
        while time.perf_counter() < deadline:
            started = time.perf_counter()
            http.get("/health")
            latencies.append((time.perf_counter() - started) * 1000)
            time.sleep(0.05)
    thread.join()
    return latencies, result["run"].requests  # type: ignore[union-attr]


def cpu_use(
    cpu_before: float | None, cpu_after: float | None, requests: int, seconds: float
) -> tuple[float | None, str]:
    """Between two ``cpu_seconds`` readings ``seconds`` apart, over ``requests``: the
    server's CPU time per request in ms, and how many cores it kept busy, as a note
    (None and "" when the server's counters could not be read)."""
    if cpu_before is None or cpu_after is None or requests <= 0 or seconds <= 0:
        return None, ""
    used = cpu_after - cpu_before
    return used * 1000 / requests, f"{used / seconds:.2f} cores busy"


def ratio_ceiling(cores: int, one_client_rps: float, four_cpu_ms: float | None) -> float | None:
    """The highest 4-client / 1-client throughput ratio ``cores`` allow: ``cores`` s of CPU a
    second over ``four_cpu_ms`` a request, against one client's ``one_client_rps``."""
    if not four_cpu_ms or one_client_rps <= 0:
        return None
    return cores * 1000 / four_cpu_ms / one_client_rps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_server_arguments(parser, port=8765)
    parser.add_argument("--tests", default=None, help="tests form field (default: every test that applies)")
    parser.add_argument("--requests", type=int, default=40, help="single-client requests (default 40)")
    parser.add_argument(
        "--map-split",
        default=None,
        help="map only the manifest rows of this split when --db needs an import (e.g. gallery: "
        "the query frames are then new photos, as in the evaluation's stride split; "
        "default: every image, as the localization issue's speed targets say)",
    )
    add_json_argument(parser)
    args = parser.parse_args(argv)

    url, headers, server = open_server(args, args.map_split)
    try:
        building_id = args.building or building_id_of(url, headers, args.name)
        manifest = args.dataset / "manifest.csv"
        singles = query_payloads(manifest, 1, limit=100)
        sequences = query_payloads(manifest, 3, limit=40)
        big = [[(name, upscaled(content))] for [(name, content)] in singles[:5]]
        pid = server.pid if server is not None else find_server_pid(int(url.rsplit(":", 1)[1]))

        timed_requests(url, building_id, singles, 3, headers, args.tests)  # warm-up
        started = time.perf_counter()
        cpu_started = cpu_seconds(pid)
        stages: dict[str, list[float]] = {}
        single, single_errors = timed_requests(url, building_id, singles, args.requests, headers, args.tests, stages)
        one_client_s = time.perf_counter() - started
        one_client_cpu, one_client_busy = cpu_use(
            cpu_started, cpu_seconds(pid), len(single) + single_errors, one_client_s
        )
        one_client_rps = len(single) / one_client_s
        large, large_errors = timed_requests(url, building_id, big, 10, headers, args.tests)
        seq, seq_errors = timed_requests(url, building_id, sequences, 15, headers, args.tests)
        cpu_started = cpu_seconds(pid)
        four = run_load(url, building_id, singles, 4, 20.0, 10 * 4 * 4, headers, args.tests, pid)
        four_cpu, four_busy = cpu_use(cpu_started, cpu_seconds(pid), four.requests, four.seconds)
        cores = len(os.sched_getaffinity(0))
        health, loaded = health_under_load(url, building_id, singles, headers, args.tests)
        memory = memory_mb(pid)

        p50 = pct(single, 50)
        size = frame_size(singles[0][0][1])
        rows = [
            [f"{size}, 1 client, p50", fmt(p50), "<= 80 ms", f"{len(single)} ok, {single_errors} errors"],
            [f"{size}, 1 client, p95", fmt(pct(single, 95)), "<= 150 ms", ""],
            ["4032x3024, p50", fmt(pct(large, 50)), "<= 150 ms", f"{len(large)} ok, {large_errors} errors"],
            ["3-image sequence, p50", fmt(pct(seq, 50)), "", f"{len(seq)} ok, {seq_errors} errors"],
            ["sequence / single (p50)", fmt(pct(seq, 50) / p50 if seq and p50 else None, "x"), "<= 2.5x", ""],
            ["1 client throughput", f"{one_client_rps:.2f} req/s", "", ""],
            ["4 clients throughput", f"{four.throughput:.2f} req/s", "", f"{four.requests} requests"],
            [
                "4 clients / 1 client",
                fmt(four.throughput / one_client_rps if one_client_rps else None, "x"),
                ">= 1.6x",
                "",
            ],
            ["4 clients errors", str(four.errors), "0", ", ".join(f"{k}: {v}" for k, v in four.error_kinds.items())],
            ["server CPU / request, 1 client", fmt(one_client_cpu), "", one_client_busy],
            ["server CPU / request, 4 clients", fmt(four_cpu), "", four_busy],
            # A 1-client request that keeps more of the cores busy finishes sooner but lowers this
            # ceiling: 4 clients can only share out the cores' CPU time ("Localization speed").
            [
                "4 clients / 1 client, ceiling",
                fmt(ratio_ceiling(cores, one_client_rps, four_cpu), "x"),
                "",
                f"{cores} cores x 1-client time / 4-client CPU",
            ],
            [
                "/health max, 3 in flight",
                fmt(max(health) if health else None),
                "<= 50 ms",
                f"{len(health)} polls during {loaded} localizes",
            ],
            ["/health p95, 3 in flight", fmt(pct(health, 95)), "", ""],
            ["server VmHWM", "-" if "VmHWM" not in memory else f"{memory['VmHWM']:.0f} MB", "", f"pid {pid}"],
        ]
        try:
            load_avg = os.getloadavg()
            rows.append(
                ["machine load (1/5/15 min)", " / ".join(f"{v:.1f}" for v in load_avg), "", f"{os.cpu_count()} CPUs"]
            )
        except OSError:
            pass
        print(table(rows, ["measure", "value", "target", "notes"]))
        # A stage an answer skipped (query expansion after an early exit) is not in its
        # timings_ms, so each stage's percentiles are over the answers that ran it.
        print(f"\nwhere the {size} single-client time goes (the server's own timings_ms):")
        print(
            table(
                [
                    [stage, f"{pct(ms, 50):.1f} ms", f"{pct(ms, 95):.1f} ms", str(len(ms))]
                    for stage, ms in stages.items()
                ],
                ["stage", "p50", "p95", "answers"],
            )
        )
        write_json(
            args.json,
            "latency",
            {
                "building": building_id,
                "frame_size": size,
                "single_p50_ms": p50,
                "single_p95_ms": pct(single, 95),
                "single_ok": len(single),
                "single_errors": single_errors,
                "large_4032x3024_p50_ms": pct(large, 50),
                "large_errors": large_errors,
                "sequence_3_p50_ms": pct(seq, 50),
                "sequence_errors": seq_errors,
                "sequence_over_single_p50": pct(seq, 50) / p50 if seq and p50 else None,
                "one_client_requests_per_s": one_client_rps,
                "four_clients_requests_per_s": four.throughput,
                "four_over_one_client": four.throughput / one_client_rps if one_client_rps else None,
                "four_over_one_client_ceiling": ratio_ceiling(cores, one_client_rps, four_cpu),
                "four_clients_requests": four.requests,
                "four_clients_errors": four.errors,
                "server_cpu_per_request_one_client_ms": one_client_cpu,
                "server_cpu_per_request_four_clients_ms": four_cpu,
                "health_max_ms_3_in_flight": max(health) if health else None,
                "health_p95_ms_3_in_flight": pct(health, 95),
                "server_vmhwm_mb": memory.get("VmHWM"),
                "stages_ms": {
                    stage: {"p50": pct(ms, 50), "p95": pct(ms, 95), "answers": len(ms)} for stage, ms in stages.items()
                },
                "targets": {
                    "single_p50_ms": 80,
                    "single_p95_ms": 150,
                    "large_4032x3024_p50_ms": 150,
                    "sequence_over_single_p50": 2.5,
                    "four_over_one_client": 1.6,
                    "four_clients_errors": 0,
                    "health_max_ms_3_in_flight": 50,
                },
            },
        )
    finally:
        stop_server(server)
    return 0


if __name__ == "__main__":
    sys.exit(main())
