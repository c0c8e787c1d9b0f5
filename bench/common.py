"""What the product benchmarks share, one copy of each: the ``wayfinder`` command, a server
started on a SQLite file (or one already running) and stopped, the loopback and free-port
checks, the server process's CPU time and memory read from /proc, the dataset and its query
photos, percentiles and tables, and the ``--json`` output.

Imports nothing heavy at the top: ``bench/fuzz.py`` is also schemathesis's hooks module, loaded
in the ``st`` process.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import secrets
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

ROOT = Path(__file__).resolve().parents[1]
DATASET = ROOT.parent / "shared" / "datasets" / "ie-tower-dev"
NAME = "ie-tower-dev"
LOOPBACK = {"127.0.0.1", "localhost", "::1", "[::1]"}
MAX_PHOTOS = 200  # photos held in memory


def wayfinder() -> list[str]:
    """The command line that runs the ``wayfinder`` CLI of this interpreter's environment."""
    script = Path(sys.executable).with_name("wayfinder")
    return [str(script)] if script.exists() else [sys.executable, "-m", "app.cli"]


# ---------------------------------------------------------------- checks


def check_loopback(url: str) -> None:
    """Stop unless ``url`` is a server on this machine."""
    host = urlparse(url).hostname or ""
    if host not in LOOPBACK and not host.startswith("127."):
        raise SystemExit(f"refusing {url}: this benchmark only targets a server on this machine (loopback)")


def check_port_free(port: int) -> None:
    """Stop unless nothing listens on 127.0.0.1:``port``. Another server there (a bench
    left running) would answer ``/health`` before ours fails to bind, and the bench would
    measure that one, with a token it does not know."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(1.0)
        if probe.connect_ex(("127.0.0.1", port)) == 0:
            raise SystemExit(f"something already listens on 127.0.0.1:{port}; stop it or pass --port")


def wait_healthy(url: str, server: subprocess.Popen | None = None, timeout_s: float = 60.0) -> None:
    """Wait until ``/health`` answers 200 (a server that is still loading its indexes);
    give up at once if ``server``, the process serving ``url``, has exited."""
    from tests.utils.health import wait_for_health

    failure = wait_for_health(url, server, timeout_s, interval_s=0.5, request_timeout_s=2.0)
    if failure is not None:
        raise SystemExit(failure)


# ---------------------------------------------------------------- the server process, from /proc


def _listening_inodes(port: int) -> set[str]:
    inodes: set[str] = set()
    for table_path in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table_path).read_text().splitlines()[1:]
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


# ---------------------------------------------------------------- photos


def query_payloads(manifest: Path, sequence: int = 1, limit: int = MAX_PHOTOS) -> list[list[tuple[str, bytes]]]:
    """Requests' files: ``[(name, bytes), ...]`` current first, from the query rows."""
    from app.evaluation.manifest import read_manifest
    from app.evaluation.protocols import Question, stride_split

    rows = read_manifest(manifest)
    try:
        questions = stride_split(rows, sequence=sequence).questions
    except ValueError:  # no walk/frame columns: consecutive query rows stand in for a walk
        queries = [row for row in rows if row.split == "query"]
        questions = [Question([*reversed(queries[max(0, i - sequence + 1) : i + 1])]) for i in range(len(queries))]
    if not questions:  # a manifest without a split: every row is a question
        questions = [Question([row]) for row in rows]
    if sequence > 1:
        full = [q for q in questions if len(q.rows) == sequence]
        questions = full or questions
    step = max(1, len(questions) // limit)
    chosen = questions[::step][:limit]
    cache: dict[Path, bytes] = {}
    return [[(row.path.name, cache.setdefault(row.path, row.path.read_bytes())) for row in q.rows] for q in chosen]


# ---------------------------------------------------------------- a server on a SQLite file, or a running one


def trained_building(db: Path, name: str) -> bool:
    """Whether the SQLite file ``db`` holds a building ``name`` with a serving index."""
    if not db.exists():
        return False
    try:
        with sqlite3.connect(db) as connection:
            row = connection.execute("SELECT serving_index_id FROM buildings WHERE name = ?", (name,)).fetchone()
    except sqlite3.Error:
        return False
    return row is not None and row[0] is not None


def split_manifest(dataset: Path, split: str, out: Path) -> Path:
    """A copy of the dataset's manifest with only the rows of ``split``, its image paths
    made absolute so that it can live at ``out``."""
    with open(dataset / "manifest.csv", newline="") as source:
        reader = csv.DictReader(source)
        rows = [row for row in reader if row.get("split") == split]
        fields = reader.fieldnames or []
    if not rows:
        raise SystemExit(f"{dataset / 'manifest.csv'} has no rows with split={split}")
    with open(out, "w", newline="") as target:
        writer = csv.DictWriter(target, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow({**row, "path": str((dataset / row["path"]).resolve())})
    return out


def start_server(
    db: Path, port: int, dataset: Path, name: str, token: str, map_split: str | None = None
) -> subprocess.Popen:
    """``wayfinder serve`` on the SQLite file ``db`` at 127.0.0.1:``port``, once healthy;
    the dataset is imported and trained first when ``db`` has no trained building ``name``."""
    env = {**os.environ, "WAYFINDER_DATABASE_URL": f"sqlite:///{db}", "WAYFINDER_ADMIN_TOKEN": token}
    env.pop("WAYFINDER_CLIENT_TOKEN", None)
    if not trained_building(db, name):
        db.parent.mkdir(parents=True, exist_ok=True)
        manifest, outside = dataset / "manifest.csv", []
        if map_split:  # its rows name the dataset's images by absolute path
            manifest, outside = split_manifest(dataset, map_split, db.with_suffix(".manifest.csv")), ["--allow-outside"]
        print(f"importing and training {manifest} into {db} (a few minutes) ...", file=sys.stderr)
        subprocess.run(
            [*wayfinder(), "import", name, str(manifest), "--graph", str(dataset / "graph.json"), "--train", *outside],
            env=env,
            check=True,
        )
    check_port_free(port)
    log = open(db.with_suffix(".server.log"), "ab")  # noqa: SIM115 - lives as long as the server
    server = subprocess.Popen(
        [*wayfinder(), "serve", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        wait_healthy(f"http://127.0.0.1:{port}", server, timeout_s=120.0)
    except BaseException:
        stop_server(server)
        raise
    return server


def stop_server(server: subprocess.Popen | None) -> None:
    """Terminate ``server`` (kill it after 20 s); None is a server someone else runs."""
    if server is not None:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()


def add_server_arguments(parser: argparse.ArgumentParser, port: int) -> None:
    """The options that say which server to measure: ``--url`` (with ``--token``), or a
    server started on ``--db`` at ``--port``; the building by ``--building`` or ``--name``."""
    parser.add_argument("--url", help="a running server (default: start one on --db)")
    parser.add_argument("--token", default=os.environ.get("WAYFINDER_ADMIN_TOKEN"), help="admin token for --url")
    parser.add_argument("--building", type=int, help="building id (default: the one named --name)")
    parser.add_argument("--name", default=NAME, help=f"building name (default {NAME})")
    parser.add_argument("--dataset", type=Path, default=DATASET)
    parser.add_argument(
        "--db",
        type=Path,
        default=Path("/tmp/wayfinder-bench/latency.db"),
        help="SQLite file of the started server (imported and trained when needed)",
    )
    parser.add_argument("--port", type=int, default=port)


def open_server(
    args: argparse.Namespace, map_split: str | None = None
) -> tuple[str, dict[str, str], subprocess.Popen | None]:
    """``(url, headers, started server or None)`` for ``add_server_arguments``'s options."""
    if args.url:
        url = args.url.rstrip("/")
        check_loopback(url)
        token = args.token
        server = None
    else:
        token = args.token or secrets.token_urlsafe(24)
        url = f"http://127.0.0.1:{args.port}"
        server = start_server(args.db.resolve(), args.port, args.dataset, args.name, token, map_split)
    return url, ({"Authorization": f"Bearer {token}"} if token else {}), server


def building_id_of(url: str, headers: dict[str, str], name: str) -> int:
    """The id of the building named ``name`` on the server at ``url`` (needs the admin token)."""
    import httpx

    for building in httpx.get(f"{url}/v1/buildings", headers=headers, timeout=30).json()["buildings"]:
        if building["name"] == name:
            return int(building["id"])
    raise SystemExit(f"no building named {name!r} on {url}; pass --building")


# ---------------------------------------------------------------- figures


def pct(values: list[float], q: float) -> float | None:
    """The ``q``-th percentile of ``values`` (None when there are none)."""
    import numpy as np

    return float(np.percentile(values, q)) if values else None


def fmt(value: float | None, unit: str = "ms") -> str:
    """``value`` for a table: whole milliseconds, or two decimals and ``unit``; "-" for None."""
    if value is None:
        return "-"
    return f"{value:.0f} ms" if unit == "ms" else f"{value:.2f}{unit}"


def table(rows: list[list[str]], header: list[str]) -> str:
    """Right-aligned columns under ``header``."""
    widths = [max(len(str(x)) for x in column) for column in zip(header, *rows, strict=True)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(str(x).rjust(w) for x, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join(lines)


def add_json_argument(parser: argparse.ArgumentParser) -> None:
    """``--json PATH``: also write the printed figures there, machine-readable."""
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures printed here as JSON")


def write_json(path: Path | None, benchmark: str, figures: dict[str, Any]) -> None:
    """``{"benchmark", "machine", "figures"}`` to ``path`` (nothing when None). Durations are
    in the unit their key names (``_ms``, ``_s``); None is a figure that could not be read."""
    if path is None:
        return
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    machine = {"cores": len(os.sched_getaffinity(0)), "cpus": os.cpu_count(), "load_1_5_15": load}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"benchmark": benchmark, "machine": machine, "figures": figures}, indent=2) + "\n")
    print(f"figures written to {path}", file=sys.stderr)
