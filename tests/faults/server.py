"""The real server as a child process, for tests that kill it.

``ServerPool`` starts ``wayfinder serve`` (the installed console script, so start-up
migrates exactly as in production) on 127.0.0.1 with a free port, a database (a
SQLite file, or any database URL such as the ``database_url`` fixture's) and the test
admin token; ``kill()`` sends SIGKILL, ``stop()`` SIGTERM, ``restart()``
starts a new process on the same database. Every wait is bounded, and the pool
kills whatever is still running when the test ends, so a failing test never leaves
a server behind. Each process logs to its own file, whose tail is put into the
assertion message when start-up fails.

Also here: the HTTP helpers the fault tests share (a synthetic building, training,
localize answers) and mount helpers for a small tmpfs.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from tests.conftest import ADMIN_TOKEN, graph_for
from tests.utils import scenes
from tests.utils.health import wait_for_health
from tests.utils.live import free_port

__all__ = [
    "Server",
    "ServerPool",
    "servers",
    "free_port",
    "wayfinder_command",
    "server_env",
    "HEADERS",
    "Building",
    "make_building",
    "train",
    "wait_for_job",
    "wait_for_state",
    "query_images",
    "localize_answers",
    "image_hashes",
    "Tmpfs",
    "tmpfs",
    "integrity",
    "scalar",
    "checkpoint",
    "cpu_seconds",
]

HEADERS = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 15.0


def wayfinder_command() -> list[str]:
    """The ``wayfinder`` console script of this interpreter's environment."""
    script = Path(sys.executable).with_name("wayfinder")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]


def database_url_of(database: Path | str) -> str:
    """A SQLite file's URL, or ``database`` itself when it already is a URL."""
    return database if isinstance(database, str) and "://" in database else f"sqlite:///{database}"


def server_env(database: Path | str, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("WAYFINDER_")}
    env.update(
        {
            "WAYFINDER_DATABASE_URL": database_url_of(database),
            "WAYFINDER_ADMIN_TOKEN": ADMIN_TOKEN,
            "WAYFINDER_LOG_LEVEL": "info",
            # The machine is shared: one localize worker is plenty for these tests.
            "WAYFINDER_CPU_WORKERS": "1",
        }
    )
    env.update(extra)
    return env


def _tail(path: Path, lines: int = 40) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


@dataclass
class Server:
    """One running ``wayfinder serve`` process on ``db_path`` (a SQLite file or a URL)."""

    db_path: Path | str
    port: int
    process: subprocess.Popen
    log_path: Path
    http: httpx.Client = field(init=False)

    def __post_init__(self) -> None:
        self.http = httpx.Client(base_url=self.url, headers=HEADERS, timeout=httpx.Timeout(60.0, connect=5.0))

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def alive(self) -> bool:
        return self.process.poll() is None

    def log(self) -> str:
        return _tail(self.log_path)

    def wait_healthy(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Until ``GET /health`` answers 200; fails early (with the log) if the process dies."""
        failure = wait_for_health(self.url, self.process, timeout_s)
        if failure is not None:
            raise AssertionError(f"{failure} during start-up:\n{self.log()}")

    def kill(self) -> None:
        """SIGKILL: no shutdown hook, no lifespan exit, no SQLite close. Waits until it is gone."""
        self.http.close()
        if self.alive():
            os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait(STOP_TIMEOUT_S)

    def stop(self) -> None:
        """SIGTERM (a clean shutdown: the lifespan closes the engine); SIGKILL if it hangs."""
        self.http.close()
        if self.alive():
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(STOP_TIMEOUT_S)


class ServerPool:
    """Starts servers and guarantees they are all dead at the end (``close``)."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.started: list[Server] = []

    def start(self, db_path: Path | str, wait: bool = True, **env: str) -> Server:
        port = free_port()
        log_path = self.workdir / f"server-{len(self.started) + 1}.log"
        with log_path.open("wb") as log:
            # Own process group: the kill reaches the server and nothing else.
            process = subprocess.Popen(
                [*wayfinder_command(), "serve", "--host", "127.0.0.1", "--port", str(port)],
                env=server_env(db_path, **env),
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        server = Server(db_path, port, process, log_path)
        self.started.append(server)
        if wait:
            server.wait_healthy()
        return server

    def restart(self, server: Server, **env: str) -> Server:
        """A new process on the same database, after the old one is gone (killed or stopped)."""
        if server.alive():
            server.stop()
        return self.start(server.db_path, **env)

    def close(self) -> None:
        for server in self.started:
            try:
                server.kill()
            except Exception:  # cleanup must reach every server
                pass


@pytest.fixture
def servers(tmp_path: Path) -> Iterator[ServerPool]:
    pool = ServerPool(tmp_path)
    try:
        yield pool
    finally:
        pool.close()


# ---------------------------------------------------------------- HTTP helpers


@dataclass
class Building:
    id: int
    tags: list[str]
    textures: dict[str, object]


def make_building(http: httpx.Client, name: str, n_places: int = 3, views: int = 2, seed: int = 100) -> Building:
    """Create a building with a chain graph and ``views`` synthetic images per place."""
    tags = [f"place-{i}" for i in range(n_places)]
    response = http.post("/v1/buildings", json={"name": name})
    assert response.status_code == 201, response.text
    building_id = response.json()["id"]
    response = http.put(f"/v1/buildings/{building_id}/graph", json=graph_for(tags))
    assert response.status_code == 200, response.text
    textures: dict[str, object] = {}
    for p, tag in enumerate(tags):
        texture = scenes.place_texture(seed + p)
        textures[tag] = texture
        files = [
            ("files", (f"{tag}-{i}.jpg", scenes.encode_jpeg(image), "image/jpeg"))
            for i, image in enumerate(scenes.sequence(texture, 1000 * (p + 1) + seed, views))
        ]
        response = http.post(
            f"/v1/buildings/{building_id}/images", files=files, data={"tag": tag, "walk": f"walk-{p}", "order": "1"}
        )
        assert response.status_code == 201, response.text
    return Building(building_id, tags, textures)


def train(http: httpx.Client, building_id: int, vocabulary_size: int = 50) -> int:
    response = http.post(f"/v1/buildings/{building_id}/train", json={"vocabulary_size": vocabulary_size})
    assert response.status_code == 202, response.text
    return int(response.json()["job_id"])


def wait_for_state(
    http: httpx.Client, job_id: int, states: set[str], timeout_s: float = 90.0, poll_s: float = 0.02
) -> dict:
    deadline = time.monotonic() + timeout_s
    body: dict = {}
    while time.monotonic() < deadline:
        body = http.get(f"/v1/jobs/{job_id}").json()
        if body["state"] in states:
            return body
        time.sleep(poll_s)
    raise AssertionError(f"job {job_id} did not reach {sorted(states)} in {timeout_s}s: {body}")


def wait_until_working(http: httpx.Client, job_id: int, progress: float = 0.05, timeout_s: float = 30.0) -> dict:
    """Until the job is ``running`` with at least ``progress`` (real work under way:
    features loaded, k-means or calibration); fails if it ends or stalls first."""
    job = wait_for_state(http, job_id, {"running", "succeeded", "failed"})
    deadline = time.monotonic() + timeout_s
    while job["state"] == "running" and job["progress"] < progress and time.monotonic() < deadline:
        time.sleep(0.01)
        job = http.get(f"/v1/jobs/{job_id}").json()
    assert job["state"] == "running" and job["progress"] >= progress, f"the kill would come too late: {job}"
    return job


def wait_for_job(http: httpx.Client, job_id: int, timeout_s: float = 90.0) -> dict:
    return wait_for_state(http, job_id, {"succeeded", "failed"}, timeout_s, poll_s=0.1)


def query_images(building: Building, per_place: int = 1) -> list[bytes]:
    """Fresh views (seeds no mapped image used) of every place, as JPEG bytes."""
    return [
        scenes.encode_jpeg(scenes.view(building.textures[tag], 50_000 + 100 * p + i)[0])
        for p, tag in enumerate(building.tags)
        for i in range(per_place)
    ]


def localize_answers(http: httpx.Client, building_id: int, queries: list[bytes]) -> list[tuple]:
    """(status, tag, confidence, index_version) per query; asserts each answer is a 200."""
    answers = []
    for i, data in enumerate(queries):
        response = http.post(
            f"/v1/buildings/{building_id}/localize", files={"image": (f"query-{i}.jpg", data, "image/jpeg")}
        )
        assert response.status_code == 200, response.text
        body = response.json()
        answers.append((body["status"], body["tag"], body["confidence"], body["index_version"]))
    return answers


def image_hashes(http: httpx.Client, building_id: int) -> list[str]:
    response = http.get(f"/v1/buildings/{building_id}/images")
    assert response.status_code == 200, response.text
    return [image["sha256"] for image in response.json()["images"]]


# ---------------------------------------------------------------- a small tmpfs


@dataclass
class Tmpfs:
    """A mounted tmpfs of a fixed size: real ENOSPC when full, real EROFS when remounted read-only."""

    path: Path
    filler: Path = field(init=False)

    def __post_init__(self) -> None:
        self.filler = self.path / "filler.bin"

    def fill(self, leave: int = 0) -> int:
        """Write until the file system refuses (ENOSPC), then give back ``leave`` bytes
        (rounded down to pages by the kernel); returns the bytes the filler holds."""
        written = 0
        chunk = b"\0" * (64 * 1024)
        with self.filler.open("ab", buffering=0) as handle:
            while True:
                try:
                    written += handle.write(chunk)
                except OSError:
                    break
            # Page-sized leftovers: fill them byte-wise so not even one SQLite page fits.
            for size in (4096, 512, 1):
                while True:
                    try:
                        written += handle.write(b"\0" * size)
                    except OSError:
                        break
            if leave:
                written = max(0, written - leave)
                handle.truncate(written)
        return written

    def free(self) -> None:
        self.filler.unlink(missing_ok=True)

    def remount(self, mode: str) -> None:
        subprocess.run(["mount", "-o", f"remount,{mode}", str(self.path)], check=True, capture_output=True, timeout=10)


@pytest.fixture
def tmpfs(tmp_path: Path, servers: ServerPool) -> Iterator[Tmpfs]:
    """A 64 MiB tmpfs under ``tmp_path``; skips the test where mounting is not permitted."""
    path = tmp_path / "tmpfs"
    path.mkdir()
    try:
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=64m,mode=0700", "tmpfs", str(path)],
            check=True,
            capture_output=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError) as exc:
        pytest.skip(f"cannot mount a tmpfs here ({exc}); the disk-full and read-only variants need one")
    mounted = Tmpfs(path)
    try:
        yield mounted
    finally:
        # A server with files open on the tmpfs would keep it busy: kill them before unmounting.
        servers.close()
        subprocess.run(["mount", "-o", "remount,rw", str(path)], capture_output=True, timeout=10)
        result = subprocess.run(["umount", str(path)], capture_output=True, timeout=10)
        if result.returncode != 0:
            subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=10)


# ---------------------------------------------------------------- the database file


def integrity(db_path: Path) -> str:
    """``PRAGMA integrity_check`` from a second connection (the server may be running)."""
    connection = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=10)
    try:
        return ";".join(row[0] for row in connection.execute("PRAGMA integrity_check"))
    finally:
        connection.close()


def scalar(db_path: Path, sql: str, *params: object) -> object:
    connection = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=10)
    try:
        row = connection.execute(sql, params).fetchone()
        return None if row is None else row[0]
    finally:
        connection.close()


def checkpoint(db_path: Path) -> None:
    """Move the WAL into the database file and truncate it to zero bytes, so that
    every later write needs fresh space (a WAL keeps its size otherwise, and writes
    into it would not notice a full disk)."""
    connection = sqlite3.connect(db_path, timeout=10)
    try:
        busy, _, _ = connection.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        assert busy == 0, "the WAL could not be checkpointed (a reader or writer was active)"
    finally:
        connection.close()


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
