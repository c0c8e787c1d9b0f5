"""Phone latency while the mapper asks for a coverage report, over HTTP.

The coverage report self-localizes up to 300 of the map's images. This measures what a
phone waits meanwhile, and how long the report takes:

1. one client's localize latency alone (p50, p95), ``--requests`` requests;
2. the coverage report alone (seconds);
3. the report again, with one client sending localize requests back to back until the
   report is done: those requests' p50, p95 and max, and the report's seconds.

Starts a server on ``--db`` as ``bench.latency`` does (importing and training
ie-tower-dev when that file has no trained building of that name), or targets ``--url``.
Prints a table; never asserts timings. Loopback only.

    python -m bench.coverage_contention [--db PATH] [--port 8766] [--per-place 20] [--json PATH]
"""

from __future__ import annotations

import argparse
import threading
import time

from bench.common import (
    add_json_argument,
    add_server_arguments,
    building_id_of,
    fmt,
    open_server,
    pct,
    query_payloads,
    stop_server,
    table,
    write_json,
)
from bench.latency import timed_requests


def coverage_seconds(url: str, building_id: int, headers: dict[str, str], per_place: int) -> tuple[float, str]:
    """One coverage report: (seconds, its HTTP status and the threads it ran on)."""
    import httpx

    started = time.perf_counter()
    response = httpx.get(
        f"{url}/v1/buildings/{building_id}/coverage", params={"per_place": per_place}, headers=headers, timeout=600
    )
    seconds = time.perf_counter() - started
    workers = response.json().get("config", {}).get("workers") if response.status_code == 200 else None
    return seconds, f"HTTP {response.status_code}, workers={workers}"


def during_coverage(
    url: str, building_id: int, payloads: list, headers: dict[str, str], per_place: int, tests: str | None
) -> tuple[list[float], int, float, str]:
    """Localize requests back to back while one coverage report runs: (their latencies in
    ms, errors, the report's seconds, its status and threads)."""
    report: dict[str, tuple[float, str]] = {}

    def ask() -> None:
        report["coverage"] = coverage_seconds(url, building_id, headers, per_place)

    thread = threading.Thread(target=ask, daemon=True)
    thread.start()
    # One connection, as the requests alone use: a new one each time would add a loopback
    # connect to every request beside the report.
    latencies, errors = timed_requests(url, building_id, payloads, 0, headers, tests, keep_going=thread.is_alive)
    thread.join()
    seconds, status = report["coverage"]
    return latencies, errors, seconds, status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_server_arguments(parser, port=8766)
    parser.add_argument("--per-place", type=int, default=20, help="the report's per_place (default 20)")
    parser.add_argument("--requests", type=int, default=40, help="localize requests alone (default 40)")
    parser.add_argument("--tests", default=None, help="tests form field (default: every test that applies)")
    add_json_argument(parser)
    args = parser.parse_args(argv)

    url, headers, server = open_server(args)
    try:
        building_id = args.building or building_id_of(url, headers, args.name)
        singles = query_payloads(args.dataset / "manifest.csv", 1, limit=100)
        timed_requests(url, building_id, singles, 3, headers, args.tests)  # warm-up
        alone, alone_errors = timed_requests(url, building_id, singles, args.requests, headers, args.tests)
        report_alone, status_alone = coverage_seconds(url, building_id, headers, args.per_place)
        during, during_errors, report_during, status_during = during_coverage(
            url, building_id, singles, headers, args.per_place, args.tests
        )
        rows = [
            ["localize alone, p50", fmt(pct(alone, 50)), f"{len(alone)} ok, {alone_errors} errors"],
            ["localize alone, p95", fmt(pct(alone, 95)), ""],
            ["coverage alone", f"{report_alone:.1f} s", f"{status_alone}, per_place={args.per_place}"],
            ["localize during coverage, p50", fmt(pct(during, 50)), f"{len(during)} ok, {during_errors} errors"],
            ["localize during coverage, p95", fmt(pct(during, 95)), ""],
            ["localize during coverage, max", fmt(max(during) if during else None), ""],
            ["coverage beside one client", f"{report_during:.1f} s", status_during],
        ]
        print(table(rows, ["measure", "value", "note"]))
        write_json(
            args.json,
            "coverage_contention",
            {
                "building": building_id,
                "per_place": args.per_place,
                "localize_alone_p50_ms": pct(alone, 50),
                "localize_alone_p95_ms": pct(alone, 95),
                "localize_alone_ok": len(alone),
                "localize_alone_errors": alone_errors,
                "coverage_alone_s": report_alone,
                "coverage_alone_status": status_alone,
                "localize_during_coverage_p50_ms": pct(during, 50),
                "localize_during_coverage_p95_ms": pct(during, 95),
                "localize_during_coverage_max_ms": max(during) if during else None,
                "localize_during_coverage_ok": len(during),
                "localize_during_coverage_errors": during_errors,
                "coverage_beside_one_client_s": report_during,
                "coverage_beside_one_client_status": status_during,
            },
        )
    finally:
        stop_server(server)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
