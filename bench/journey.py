"""A journey's observation latency over HTTP against the journeys issue's targets.

Against a running server (``--url``) or one it starts (``wayfinder serve``), on ie-tower-dev
(imported and trained into ``--db`` when that file has none, as ``bench.latency`` does) or, with
``--synthetic``, on a building of the tests' own synthetic scenes (1280x720 photos of
``--places`` places, a graph of ``--nodes`` places in a corridor with an elevator to a second
floor), made on a fresh SQLite file. Then, one client, in rounds, each round in turn:

1. ``localize`` with one 1280x720 photo;
2. an observation of a journey with the same photo;
3. an observation of another journey without a photo (``steps``), its belief spread over the
   whole building (no start known: every place moves, the filter's costliest case);
4. ``GET`` of that journey: the least a request on this server costs, for scale.

Prints the medians and p90 of each, and of the photo observation's extra over localize, beside
the targets (at most 5 ms more; at most 10 ms without a photo), the server process's mean CPU
time per request of each kind (from /proc, when the server is local: unlike the latencies it
hardly moves with the machine's load), and the servers' own ``timings_ms`` of the
observations. Never asserts. Loopback only.

    python -m bench.journey [--synthetic] [--rounds 40] [--pause-ms 0] [--url URL --token T --building ID]
        [--db PATH] [--port 8766] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import (
    add_json_argument,
    add_server_arguments,
    building_id_of,
    check_port_free,
    cpu_seconds,
    find_server_pid,
    fmt,
    open_server,
    pct,
    query_payloads,
    stop_server,
    table,
    wait_healthy,
    wayfinder,
    write_json,
)

#: The issue's targets: the photo observation's extra over localize, the one without a photo.
PHOTO_EXTRA_MS = 5.0
NO_PHOTO_MS = 10.0


def synthetic_server(port: int, places: int, nodes: int) -> tuple[str, dict[str, str], subprocess.Popen, int, list]:
    """A server on a fresh SQLite file with a trained synthetic building: (url, headers,
    server, building id, one query photo per trained place as ``[(name, bytes)]``)."""
    import httpx

    from tests.utils import scenes

    token = secrets.token_urlsafe(24)
    db = Path(tempfile.mkdtemp(prefix="wayfinder-bench-journey-")) / "journey.db"
    env = {**os.environ, "WAYFINDER_DATABASE_URL": f"sqlite:///{db}", "WAYFINDER_ADMIN_TOKEN": token}
    env.pop("WAYFINDER_CLIENT_TOKEN", None)
    check_port_free(port)
    log = open(db.with_suffix(".server.log"), "ab")  # noqa: SIM115 - lives as long as the server
    server = subprocess.Popen(
        [*wayfinder(), "serve", "--host", "127.0.0.1", "--port", str(port)], env=env, stdout=log, stderr=log
    )
    url, headers = f"http://127.0.0.1:{port}", {"Authorization": f"Bearer {token}"}
    try:
        wait_healthy(url, server, timeout_s=120.0)
        http = httpx.Client(base_url=url, headers=headers, timeout=300)
        building_id = http.post("/v1/buildings", json={"name": "Synthetic journeys"}).json()["id"]
        half = nodes // 2
        tags = [f"f{0 if i < half else 1}/p{i}" for i in range(nodes)]
        graph = {
            "nodes": [{"tag": t, "name": f"Place {i}", "floor": 0 if i < half else 1} for i, t in enumerate(tags)],
            "edges": [
                {"from": a, "to": b, "steps": 8 + i % 7}
                for i, (a, b) in enumerate(zip(tags, tags[1:], strict=False))
                if i != half - 1
            ]
            + [{"from": tags[0], "to": tags[half], "steps": 3, "via": "elevator"}],
        }
        response = http.put(f"/v1/buildings/{building_id}/graph", json=graph)
        assert response.status_code == 200, response.text
        queries = []
        for p in range(places):
            texture = scenes.place_texture(300 + p, (1280, 720))
            files = [
                ("files", (f"{p}-{i}.jpg", scenes.encode_jpeg(image), "image/jpeg"))
                for i, image in enumerate(scenes.sequence(texture, 1000 * (p + 1), 3))
            ]
            data = {"tag": tags[p * (nodes // places)], "walk": f"walk-{p}", "order": "1"}
            assert http.post(f"/v1/buildings/{building_id}/images", files=files, data=data).status_code == 201
            queries.append([(f"q{p}.jpg", scenes.encode_jpeg(scenes.view(texture, seed=77 + p)[0]))])
        job = http.post(f"/v1/buildings/{building_id}/train", json={}).json()["job_id"]
        while http.get(f"/v1/jobs/{job}").json()["state"] not in ("succeeded", "failed"):
            time.sleep(0.5)
        assert http.get(f"/v1/jobs/{job}").json()["state"] == "succeeded"
    except BaseException:
        stop_server(server)
        raise
    return url, headers, server, building_id, queries


KINDS = ("localize", "observation_photo", "observation_no_photo", "journey_state")


def run(
    url: str,
    headers: dict[str, str],
    building_id: int,
    photos: list,
    rounds: int,
    pid: int | None,
    pause_s: float = 0.0,
) -> dict:
    """The rounds (module docstring); the latencies in ms of each kind, the server's CPU ms
    spent on them (``pid``'s, None when not local), and the requests' own timings.
    ``pause_s``: the wait before each request (a phone sends one every few seconds)."""
    import httpx

    kinds = KINDS
    latencies: dict[str, list[float]] = {kind: [] for kind in kinds}
    cpu_ms: dict[str, float] = {kind: 0.0 for kind in kinds}
    server_ms: dict[str, dict[str, list[float]]] = {kind: {} for kind in kinds}
    errors = 0
    with httpx.Client(base_url=url, headers=headers, timeout=120) as http:
        base = f"/v1/buildings/{building_id}"
        seen = http.post(f"{base}/journeys", json={}).json()["id"]
        walked = http.post(f"{base}/journeys", json={}).json()["id"]
        for i in range(-3, rounds):  # three rounds of warm-up
            (name, content), *_ = photos[i % len(photos)]
            files = {"image": (name, content, "image/jpeg")}
            requests = (
                ("localize", lambda files=files: http.post(f"{base}/localize", files=files)),
                (
                    "observation_photo",
                    lambda files=files: http.post(f"{base}/journeys/{seen}/observations", files=files),
                ),
                (
                    "observation_no_photo",
                    lambda: http.post(f"{base}/journeys/{walked}/observations", data={"steps": "9"}),
                ),
                ("journey_state", lambda: http.get(f"{base}/journeys/{walked}")),
            )
            # Each round in another order, so that no kind always runs right after another.
            for kind, send in requests[i % 4 :] + requests[: i % 4]:
                time.sleep(pause_s)
                cpu_started = cpu_seconds(pid)
                started = time.perf_counter()
                response = send()
                elapsed = (time.perf_counter() - started) * 1000
                cpu_ended = cpu_seconds(pid)
                if i >= 0 and cpu_started is not None and cpu_ended is not None:
                    cpu_ms[kind] += (cpu_ended - cpu_started) * 1000
                if response.status_code != 200:
                    errors += 1
                    print(f"{kind}: {response.status_code} {response.text[:200]}", file=sys.stderr)
                    continue
                if i >= 0:
                    latencies[kind].append(elapsed)
                    for stage, ms in response.json().get("timings_ms", {}).items():
                        server_ms[kind].setdefault(stage, []).append(float(ms))
    return {
        "latencies": latencies,
        "cpu_ms": cpu_ms if pid is not None else None,
        "server_ms": server_ms,
        "errors": errors,
    }


def figures(result: dict) -> dict:
    lat = result["latencies"]
    out: dict = {"errors": result["errors"], "rounds": len(lat["localize"])}
    for kind, values in lat.items():
        cpu = result["cpu_ms"][kind] / len(values) if result["cpu_ms"] is not None and values else None
        out[kind] = {"p50_ms": pct(values, 50), "p90_ms": pct(values, 90), "n": len(values), "cpu_mean_ms": cpu}
    extra = [o - loc for o, loc in zip(lat["observation_photo"], lat["localize"], strict=False)]
    out["photo_extra"] = {
        "p50_of_differences_ms": pct(extra, 50),
        "difference_of_p50_ms": (out["observation_photo"]["p50_ms"] or 0) - (out["localize"]["p50_ms"] or 0),
        "difference_of_p90_ms": (out["observation_photo"]["p90_ms"] or 0) - (out["localize"]["p90_ms"] or 0),
        "target_ms": PHOTO_EXTRA_MS,
    }
    out["observation_no_photo"]["target_ms"] = NO_PHOTO_MS
    out["server_ms"] = {
        kind: {stage: {"p50": pct(v, 50), "p90": pct(v, 90)} for stage, v in stages.items()}
        for kind, stages in result["server_ms"].items()
    }
    return out


def report(out: dict, where: str) -> str:
    rows = [
        [
            kind,
            fmt2(out[kind]["p50_ms"]),
            fmt2(out[kind]["p90_ms"]),
            fmt2(out[kind]["cpu_mean_ms"]),
            str(out[kind]["n"]),
        ]
        for kind in KINDS
    ]
    extra = out["photo_extra"]
    lines = [
        f"{where}: {out['rounds']} rounds, {out.get('pause_ms', 0):g} ms before each request, {out['errors']} errors",
        table(rows, ["request", "p50", "p90", "server CPU, mean", "n"]),
        "",
        f"photo observation - localize: p50 difference {fmt2(extra['difference_of_p50_ms'])}, "
        f"p90 difference {fmt2(extra['difference_of_p90_ms'])}, median of paired differences "
        f"{fmt2(extra['p50_of_differences_ms'])} (target <= {PHOTO_EXTRA_MS:g} ms)",
        f"observation without a photo: p50 {fmt2(out['observation_no_photo']['p50_ms'])}, "
        f"p90 {fmt2(out['observation_no_photo']['p90_ms'])} (target <= {NO_PHOTO_MS:g} ms)",
        "",
        "server timings_ms, p50:",
    ]
    for kind, stages in out["server_ms"].items():
        lines.append(f"  {kind}: " + ", ".join(f"{s} {fmt2(v['p50'])}" for s, v in stages.items()))
    return "\n".join(lines)


def fmt2(value: float | None) -> str:
    return fmt(value, " ms") if value is not None else "-"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_server_arguments(parser, port=8766)
    parser.add_argument("--synthetic", action="store_true", help="a synthetic building instead of ie-tower-dev")
    parser.add_argument("--places", type=int, default=6, help="trained synthetic places (default 6)")
    parser.add_argument("--nodes", type=int, default=60, help="synthetic graph places (default 60)")
    parser.add_argument("--rounds", type=int, default=40, help="measured rounds (default 40)")
    parser.add_argument(
        "--pause-ms",
        type=float,
        default=0.0,
        help="wait before each request (default 0: back to back; a phone sends one every few seconds)",
    )
    add_json_argument(parser)
    args = parser.parse_args(argv)
    if args.synthetic:
        url, headers, server, building_id, photos = synthetic_server(args.port, args.places, args.nodes)
        where = f"synthetic building ({args.places} trained places, {args.nodes} graph places, 1280x720 photos)"
    else:
        url, headers, server = open_server(args)
        where = f"{args.name} ({args.dataset})"
    try:
        if not args.synthetic:
            building_id = args.building or building_id_of(url, headers, args.name)
            photos = query_payloads(args.dataset / "manifest.csv", 1, limit=60)
        pid = server.pid if server is not None else find_server_pid(int(url.rsplit(":", 1)[1]))
        out = figures(run(url, headers, building_id, photos, args.rounds, pid, args.pause_ms / 1000))
        out["pause_ms"] = args.pause_ms
    finally:
        stop_server(server)
    print(report(out, where))
    write_json(args.json, "journey", {"where": where, **out})
    return 0 if out["errors"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
