"""Two API replicas and job workers on one real PostgreSQL, over loopback.

    python -m bench.replicas [--seconds 15] [--json PATH]

Starts a throwaway PostgreSQL (``tests/pg_test_server.sh``), makes a fresh database on it,
starts replicas A and B (``wayfinder serve`` with ``WAYFINDER_RUN_JOBS=false``) and worker 1
(``wayfinder worker``), then checks and prints:

1. a building mapped through A (synthetic textured scenes) and trained through B;
2. localize through both replicas, two clients each, while a second training runs: 0 errors;
3. worker 1 killed with SIGKILL mid-training; worker 2 finishes the job once the heartbeat
   is stale;
4. after the job succeeds, how long until both replicas answer with the new ``index_version``
   (target: within 5 s);
5. requests per second of 4 clients against one replica, against both (2 each), and
   against both behind nginx running ``deploy/nginx.conf`` (the compose ``proxy``), with
   the upstream names pointed at the two loopback ports; nginx's access log shows how
   the proxy spread the requests. Skipped, and said so, when ``nginx`` is not installed
   (``apt-get install nginx-light``).

Exits non-zero when a check fails. Everything is stopped at the end. On 2 cores this
shows correctness, not speed-up: the replicas share the same two cores.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx

from bench.common import ROOT, add_json_argument, wait_healthy, wayfinder, write_json
from tests.faults.server import make_building, query_images, wait_until_working
from tests.utils.live import LocalizeClients, free_port

PG_SCRIPT = ROOT / "tests" / "pg_test_server.sh"
NGINX_CONF = ROOT / "deploy" / "nginx.conf"
TOKEN = "replicas-bench-token"
ENV = {
    "WAYFINDER_ADMIN_TOKEN": TOKEN,
    "WAYFINDER_RUN_JOBS": "false",
    "WAYFINDER_INDEX_POLL_S": "1",
    "WAYFINDER_JOB_HEARTBEAT_S": "1",
    "WAYFINDER_JOB_STALE_S": "5",
    "WAYFINDER_CPU_WORKERS": "1",
    "WAYFINDER_LOG_LEVEL": "warning",
}


class Processes:
    """Every started process, killed (process group) at the end."""

    def __init__(self, folder: Path, database_url: str) -> None:
        self.folder, self.database_url, self.started = folder, database_url, []

    def start(self, name: str, *args: str, **env: str) -> subprocess.Popen:
        merged = {k: v for k, v in os.environ.items() if not k.startswith("WAYFINDER_")}
        merged.update({**ENV, "WAYFINDER_DATABASE_URL": self.database_url, **env})
        with (self.folder / f"{name}.log").open("wb") as log:
            process = subprocess.Popen(
                [*wayfinder(), *args],
                env=merged,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        self.started.append(process)
        return process

    @staticmethod
    def kill(process: subprocess.Popen) -> None:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(20)

    def close(self) -> None:
        for process in self.started:
            try:
                self.kill(process)
            except Exception:  # reach every process
                pass


def _proxy_config(folder: Path, listen_port: int, upstream_ports: list[int]) -> Path:
    """``deploy/nginx.conf`` inside a minimal main config, its two upstream servers and its
    listen port moved to loopback, every path inside ``folder``."""
    site = NGINX_CONF.read_text()
    for name, port in zip(("api-1", "api-2"), upstream_ports, strict=True):
        if f"server {name}:8000;" not in site:
            raise SystemExit(f"{NGINX_CONF} no longer names upstream {name}:8000; update this bench")
        site = site.replace(f"server {name}:8000;", f"server 127.0.0.1:{port};")
    if "listen 80;" not in site:
        raise SystemExit(f"{NGINX_CONF} no longer listens on 80; update this bench")
    site = site.replace("listen 80;", f"listen 127.0.0.1:{listen_port};")
    temp = folder / "nginx-temp"
    temp.mkdir()
    temp.chmod(0o777)  # nginx's workers run as nobody when started as root
    conf = folder / "nginx.conf"
    conf.write_text(f"""pid {folder}/nginx.pid;
error_log {folder}/nginx-error.log warn;
events {{ worker_connections 256; }}
http {{
    log_format upstream '$upstream_addr $status';
    access_log {folder}/nginx-access.log upstream;
    client_body_temp_path {temp}/body;
    proxy_temp_path {temp}/proxy;
    fastcgi_temp_path {temp}/fastcgi;
    uwsgi_temp_path {temp}/uwsgi;
    scgi_temp_path {temp}/scgi;
{site}
}}
""")
    return conf


def _start_proxy(processes: Processes, upstreams: list[httpx.Client]) -> httpx.Client | None:
    """nginx in front of the replicas, or None when nginx is not installed."""
    nginx = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if nginx is None:
        return None
    port = free_port()
    conf = _proxy_config(processes.folder, port, [c.base_url.port for c in upstreams])
    subprocess.run([nginx, "-t", "-c", str(conf)], check=True, capture_output=True)
    with (processes.folder / "nginx.log").open("wb") as log:
        processes.started.append(
            subprocess.Popen(
                [nginx, "-c", str(conf), "-g", "daemon off;"],
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        )
    url = f"http://127.0.0.1:{port}"
    wait_healthy(url, processes.started[-1])
    return httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60)


def _replica(processes: Processes, name: str) -> httpx.Client:
    port = free_port()
    server = processes.start(name, "serve", "--host", "127.0.0.1", "--port", str(port))
    url = f"http://127.0.0.1:{port}"
    wait_healthy(url, server)
    return httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60)


def _version(client: httpx.Client, building_id: int, photo: bytes) -> int | None:
    response = client.post(f"/v1/buildings/{building_id}/localize", files={"image": ("q.jpg", photo, "image/jpeg")})
    return response.json().get("index_version") if response.status_code == 200 else None


class Load(LocalizeClients):
    """Closed-loop localize clients (``tests.utils.live.LocalizeClients``), counted:
    ``ok`` 200 answers, ``errors`` the rest, ``versions`` the index versions answered."""

    def __init__(self, targets: list[httpx.Client], building_id: int, photos: list[bytes]) -> None:
        super().__init__([str(t.base_url) for t in targets], building_id, photos)

    @property
    def ok(self) -> int:
        return sum(1 for status, _ in self.all_answers() if status == 200)

    @property
    def errors(self) -> int:
        return sum(1 for status, _ in self.all_answers() if status != 200)

    @property
    def versions(self) -> set[int | None]:
        return {body.get("index_version") for status, body in self.all_answers() if status == 200}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=15.0, help="seconds of each throughput run (default 15)")
    add_json_argument(parser)
    args = parser.parse_args(argv)
    figures: dict = {}
    folder = Path(os.environ.get("TMPDIR", "/tmp")) / f"wayfinder-replicas-{uuid.uuid4().hex[:8]}"
    folder.mkdir(parents=True)
    # A server someone else started (say, for the test suite) is used and left running.
    was_running = subprocess.run(["bash", str(PG_SCRIPT), "status"], capture_output=True).returncode == 0
    started = subprocess.run(["bash", str(PG_SCRIPT), "start"], capture_output=True, text=True, check=True)
    admin_url = started.stdout.strip().splitlines()[-1].split("=", 1)[1]
    database = f"wf_replicas_{uuid.uuid4().hex[:8]}"
    from sqlalchemy import create_engine, make_url

    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.exec_driver_sql(f'CREATE DATABASE "{database}"')
    database_url = make_url(admin_url).set(database=database).render_as_string(hide_password=False)
    processes = Processes(folder, database_url)
    failures: list[str] = []
    try:
        from app.db import migrate_to_head

        migrate_to_head(database_url)
        a, b = _replica(processes, "replica-a"), _replica(processes, "replica-b")
        worker_1 = processes.start("worker-1", "worker")
        building = make_building(a, "Replicated Tower", n_places=4, views=3)
        photos = query_images(building)
        first = b.post(f"/v1/buildings/{building.id}/train", json={"vocabulary_size": 80}).json()["job_id"]
        _wait_job(a, first)
        _both_serve(a, b, building.id, photos[0], 1, failures)

        with Load([a, a, b, b], building.id, photos) as during:
            job_id = b.post(f"/v1/buildings/{building.id}/train", json={"vocabulary_size": 80}).json()["job_id"]
            wait_until_working(a, job_id)
            processes.kill(worker_1)
            killed_at = time.perf_counter()
            processes.start("worker-2", "worker")
            done = _wait_job(a, job_id)
            finished_at = time.perf_counter()
            seen = _both_serve(a, b, building.id, photos[0], 2, failures)
        print(
            f"training through B while 4 clients localized on A and B: {during.ok} answers, {during.errors} errors, "
            f"versions seen {sorted(v for v in during.versions if v is not None)}"
        )
        print(
            f"worker 1 killed mid-training; worker 2 finished the job {finished_at - killed_at:.1f} s later "
            f"(state {done['state']}, version {(done.get('result') or {}).get('version')})"
        )
        print(f"both replicas answered with version 2 within {seen:.1f} s of the job's success (target 5 s)")
        figures["during_training"] = {
            "answers": during.ok,
            "errors": during.errors,
            "versions_seen": sorted(v for v in during.versions if v is not None),
        }
        figures["worker_takeover_s"] = finished_at - killed_at
        figures["rerun_job_state"] = done["state"]
        figures["new_version_on_both_replicas_s"] = seen
        figures["new_version_target_s"] = 5.0
        if during.errors:
            failures.append(f"{during.errors} localize errors during training")
        if done["state"] != "succeeded":
            failures.append(f"the re-run job ended {done['state']}: {done.get('error')}")

        runs = [("1 replica (A), 4 clients", [a] * 4), ("2 replicas, 2 clients each", [a, a, b, b])]
        proxy = _start_proxy(processes, [a, b])
        if proxy is None:
            print("nginx is not installed: the run behind deploy/nginx.conf is skipped")
        else:
            runs.append(("2 replicas behind nginx (deploy/nginx.conf), 4 clients", [proxy] * 4))
        for label, targets in runs:
            with Load(targets, building.id, photos) as run:
                time.sleep(args.seconds)
            print(f"{label}: {run.ok / run.seconds:.2f} requests/s, {run.errors} errors")
            figures.setdefault("throughput", []).append(
                {"run": label, "requests_per_s": run.ok / run.seconds, "errors": run.errors}
            )
            if run.errors:
                failures.append(f"{run.errors} errors with {label}")
        if proxy is not None:
            spread = _proxy_spread(processes.folder / "nginx-access.log")
            print(f"nginx sent requests to: {spread}")
            figures["proxy_spread"] = spread
            if len([upstream for upstream in spread if upstream != "-"]) != 2:
                failures.append(f"the proxy did not use both replicas: {spread}")
    finally:
        processes.close()
        admin.dispose()
        if not was_running:
            subprocess.run(["bash", str(PG_SCRIPT), "stop"], capture_output=True)
    for failure in failures:
        print(f"FAILED: {failure}", file=sys.stderr)
    write_json(args.json, "replicas", {**figures, "failures": failures})
    return 1 if failures else 0


def _proxy_spread(access_log: Path) -> dict[str, dict[str, int]]:
    """Requests per upstream address and status, from the access log's '$upstream_addr $status' lines."""
    spread: dict[str, dict[str, int]] = {}
    for line in access_log.read_text().splitlines():
        upstream, status = line.rsplit(" ", 1)
        per_status = spread.setdefault(upstream, {})
        per_status[status] = per_status.get(status, 0) + 1
    return spread


def _wait_job(client: httpx.Client, job_id: int, timeout_s: float = 180.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in ("succeeded", "failed"):
            return job
        time.sleep(0.2)
    raise SystemExit(f"job {job_id} did not finish in {timeout_s:.0f} s: {job}")


def _both_serve(
    a: httpx.Client,
    b: httpx.Client,
    building_id: int,
    photo: bytes,
    version: int,
    failures: list[str],
    within_s: float = 5.0,
) -> float:
    """Seconds until both replicas answer with ``version`` (a failure past ``within_s``)."""
    started = time.perf_counter()
    while time.perf_counter() - started < within_s:
        if _version(a, building_id, photo) == version and _version(b, building_id, photo) == version:
            return time.perf_counter() - started
        time.sleep(0.1)
    failures.append(f"the replicas did not both serve version {version} within {within_s} s")
    return time.perf_counter() - started


if __name__ == "__main__":
    sys.exit(main())
