"""``wayfinder backup`` / ``restore``: an online copy of the live SQLite database, and putting it back.

The copy is taken while the app runs (and while another thread writes), restored into
a fresh file, and a second app on that file must answer localize exactly as the first.
"""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
import threading
from contextlib import closing
from pathlib import Path

import pytest

from app.cli import main
from app.config import Settings
from app.db import create_engine_from_settings, create_session_factory, head_revision, migrate_to_head, session_scope
from app.models import Building, Node
from app.services.backup import backup_database, sqlite_file
from tests.conftest import ADMIN_TOKEN, build_trained
from tests.utils.questions import probe_questions

pytestmark = pytest.mark.sqlite_only("wayfinder backup/restore copy SQLite files (PostgreSQL: pg_dump)")


def _file_of(settings: Settings) -> Path:
    return Path(settings.database_url.removeprefix("sqlite:///"))


def _queries(info) -> list:
    return probe_questions(info, seed=600)


def _answers(client, building_id: int, queries) -> list[dict]:
    answers = []
    for files in queries:
        response = client.post(f"/v1/buildings/{building_id}/localize", files=files)
        assert response.status_code == 200, response.text
        body = response.json()
        body.pop("timings_ms")
        answers.append(body)
    return answers


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_backup_while_serving_restores_to_identical_localize_answers(
    settings_factory, make_client, admin_headers, tmp_path, monkeypatch, capsys
):
    settings = settings_factory()
    backup = tmp_path / "backups" / "wayfinder-backup.db"
    backup.parent.mkdir()
    with make_client(settings) as client:
        building_id, info = build_trained(client, admin_headers)
        queries = _queries(info)
        before = _answers(client, building_id, queries)
        monkeypatch.setenv("WAYFINDER_DATABASE_URL", settings.database_url)
        assert main(["backup", str(backup)]) == 0
        out = capsys.readouterr().out
        assert "1 building(s)" in out and "'Synthetic Tower', 6 image(s), index v1" in out
        # Written after the backup: a point-in-time copy must not contain it.
        assert client.post("/v1/buildings", json={"name": "After Backup"}, headers=admin_headers).status_code == 201
    assert {status for status in (a["status"] for a in before)} >= {"localized", "not_found"}
    assert not Path(f"{backup}-wal").exists(), "a backup must be one self-contained file"
    assert list(backup.parent.iterdir()) == [backup], "no temporary file may be left beside the backup"
    with sqlite3.connect(backup) as copy:
        assert copy.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
        assert copy.execute("PRAGMA integrity_check").fetchone()[0] == "ok"

    restored = tmp_path / "elsewhere" / "restored.db"
    restored.parent.mkdir()
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", f"sqlite:///{restored}")
    assert main(["restore", str(backup)]) == 0
    assert "restored" in capsys.readouterr().out
    second = Settings(database_url=f"sqlite:///{restored}", admin_token=ADMIN_TOKEN)
    with make_client(second) as client:
        names = [b["name"] for b in client.get("/v1/buildings", headers=admin_headers).json()["buildings"]]
        assert names == ["Synthetic Tower"]
        after = _answers(client, building_id, queries)
    assert after == before


def test_backup_during_concurrent_writes_is_a_consistent_snapshot(settings_factory, tmp_path):
    settings = settings_factory()
    engine = create_engine_from_settings(settings)
    session_factory = create_session_factory(engine)
    stop, errors, written = threading.Event(), [], [0]

    def writer() -> None:
        # Each transaction adds a building and its node: a torn copy would show one without the other.
        try:
            while not stop.is_set():
                with session_scope(session_factory) as session:
                    building = Building(name=f"b{written[0]}")
                    session.add(building)
                    session.flush()
                    session.add(Node(building_id=building.id, tag="hall", name="Hall"))
                written[0] += 1
        except Exception as exc:  # reported by the main thread
            errors.append(exc)

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        while written[0] < 20 and thread.is_alive():
            threading.Event().wait(0.01)
        counts = []
        for i in range(3):
            summary = backup_database(settings.database_url, tmp_path / f"copy-{i}.db")
            with sqlite3.connect(tmp_path / f"copy-{i}.db") as copy:
                assert copy.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
                buildings = copy.execute("SELECT count(*) FROM buildings").fetchone()[0]
                orphans = copy.execute(
                    "SELECT count(*) FROM buildings b WHERE NOT EXISTS "
                    "(SELECT 1 FROM nodes n WHERE n.building_id = b.id)"
                ).fetchone()[0]
                names = {row[0] for row in copy.execute("SELECT name FROM buildings")}
            assert orphans == 0
            assert names == {f"b{j}" for j in range(buildings)}, "a snapshot holds a prefix of the commits"
            assert len(summary.buildings) == buildings
            counts.append(buildings)
        final_at_last_backup = counts[-1]
        while written[0] <= final_at_last_backup + 5 and thread.is_alive():
            threading.Event().wait(0.01)
    finally:
        stop.set()
        thread.join(timeout=30)
        engine.dispose()
    assert not errors, errors
    assert counts == sorted(counts) and counts[0] >= 20
    assert written[0] > counts[-1], "the writer kept committing during and after the backups"


def _wayfinder_db(path: Path) -> Path:
    migrate_to_head(f"sqlite:///{path}")
    return path


def test_restore_refuses_what_is_not_a_current_wayfinder_database(settings_factory, tmp_path, monkeypatch, capsys):
    settings = settings_factory()
    engine = create_engine_from_settings(settings)
    with session_scope(create_session_factory(engine)) as session:
        session.add(Building(name="Keep Me"))
    engine.dispose()
    live = _file_of(settings)
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", settings.database_url)

    text = tmp_path / "notes.db"
    text.write_text("this is not a database\n" * 100)
    empty = tmp_path / "empty.db"
    empty.write_bytes(b"")
    foreign = tmp_path / "foreign.db"
    with sqlite3.connect(foreign) as connection:
        connection.execute("CREATE TABLE songs (id INTEGER PRIMARY KEY, title TEXT)")
    old = _wayfinder_db(tmp_path / "old.db")
    with sqlite3.connect(old) as connection:
        connection.execute("UPDATE alembic_version SET version_num = '0000_older'")
    two_heads = _wayfinder_db(tmp_path / "two_heads.db")
    with sqlite3.connect(two_heads) as connection:
        connection.execute("INSERT INTO alembic_version (version_num) VALUES ('0000_other')")
    inconsistent = _wayfinder_db(tmp_path / "inconsistent.db")
    with closing(sqlite3.connect(inconsistent)) as connection, connection:
        connection.execute("CREATE TABLE t (a INTEGER, b INTEGER)")
        connection.execute("CREATE INDEX ix_t_a ON t (a)")
        connection.executemany("INSERT INTO t VALUES (?, ?)", [(i, 100 + i) for i in range(10)])
    with closing(sqlite3.connect(inconsistent)) as connection, connection:
        # Every page still reads, but the index no longer matches its table: only SQLite's
        # integrity_check sees it.
        connection.execute("PRAGMA writable_schema = ON")
        connection.execute("UPDATE sqlite_master SET sql = 'CREATE INDEX ix_t_a ON t (b)' WHERE name = 'ix_t_a'")
    damaged = _wayfinder_db(tmp_path / "damaged.db")
    data = bytearray(damaged.read_bytes())
    data[4096:] = b"\x55" * (len(data) - 4096)  # page 1 (the schema) survives; every table's pages do not
    damaged.write_bytes(bytes(data))

    cases = [
        (text, "not an SQLite database"),
        (empty, "is empty"),
        (foreign, "is not a Wayfinder database"),
        (old, "is at migration '0000_older'"),
        (two_heads, "has no single migration revision"),
        (damaged, "damaged.db"),
        (inconsistent, "inconsistent.db failed the integrity check: row 1 missing from index ix_t_a"),
        (tmp_path / "missing.db", "does not exist"),
    ]
    before = _sha256(live)
    for path, message in cases:
        assert main(["restore", str(path)]) == 2, path
        err = capsys.readouterr().err
        assert message in err, (path, err)
        assert _sha256(live) == before, f"{path.name}: the live database must be untouched"
    assert sorted(p.name for p in live.parent.iterdir() if p.name.endswith(".tmp")) == []

    # A good backup of the same database restores, and replaces it whole.
    good = tmp_path / "good.db"
    shutil.copy(_wayfinder_db(tmp_path / "blank.db"), good)
    assert main(["restore", str(good)]) == 0
    with sqlite3.connect(live) as connection:
        assert connection.execute("SELECT count(*) FROM buildings").fetchone()[0] == 0


def _backup_at_0003(path: Path, building: str) -> Path:
    """A backup as a Wayfinder at migration 0003 (before graph_version) wrote it."""
    from alembic import command

    from app.db import _alembic_config

    _wayfinder_db(path)
    with closing(sqlite3.connect(path)) as connection, connection:
        connection.execute("INSERT INTO buildings (id, name, created_at) VALUES (1, ?, CURRENT_TIMESTAMP)", (building,))
        connection.execute("INSERT INTO nodes (building_id, tag, name) VALUES (1, 'lobby', 'Lobby')")
    command.downgrade(_alembic_config(f"sqlite:///{path}"), "0003")
    # One file, as `wayfinder backup` writes it: a WAL file left beside it would be folded
    # into it whenever its last connection closes, and its bytes would change.
    with closing(sqlite3.connect(path)) as connection:
        connection.execute("PRAGMA journal_mode=DELETE")
    return path


def test_a_backup_from_before_an_upgrade_is_migrated_as_it_is_restored(settings_factory, tmp_path, monkeypatch, capsys):
    settings = settings_factory()
    live = _file_of(settings)
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", settings.database_url)
    old = _backup_at_0003(tmp_path / "before-upgrade.db", "Old Tower")
    old_bytes = _sha256(old)
    assert main(["restore", str(old)]) == 0
    assert "Old Tower" in capsys.readouterr().out
    assert _sha256(old) == old_bytes, "the backup itself is only read"
    with closing(sqlite3.connect(live)) as connection:
        assert connection.execute("SELECT version_num FROM alembic_version").fetchone()[0] == head_revision()
        assert connection.execute("SELECT name, graph_version FROM buildings").fetchall() == [("Old Tower", 0)]
        assert connection.execute("SELECT count(*) FROM nodes").fetchone()[0] == 1
        assert connection.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    assert [p.name for p in live.parent.iterdir() if ".restore-" in p.name or p.name.endswith(".tmp")] == []

    # A copy that cannot be migrated (here the column it would add is already there) leaves
    # the live database as it was.
    broken = _backup_at_0003(tmp_path / "broken.db", "Broken Tower")
    with closing(sqlite3.connect(broken)) as connection:
        connection.execute("ALTER TABLE buildings ADD COLUMN graph_version INTEGER")
    before = _sha256(live)
    assert main(["restore", str(broken)]) == 2
    err = capsys.readouterr().err
    assert "is at migration '0003' and could not be migrated" in err, err
    assert _sha256(live) == before
    assert [p.name for p in live.parent.iterdir() if ".restore-" in p.name or p.name.endswith(".tmp")] == []


def test_postgres_and_bad_targets_are_refused_clearly(settings_factory, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", "postgresql+psycopg://user:secret@db.example/wayfinder")
    assert main(["backup", str(tmp_path / "x.db")]) == 2
    assert "pg_dump" in capsys.readouterr().err
    assert main(["restore", str(tmp_path / "x.db")]) == 2
    assert "pg_restore" in capsys.readouterr().err

    settings = settings_factory()
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", settings.database_url)
    assert main(["backup", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main(["backup", str(tmp_path / "no" / "such" / "folder.db")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["backup", str(_file_of(settings))]) == 2
    assert "live database itself" in capsys.readouterr().err


@pytest.mark.parametrize("url", ["sqlite://", "sqlite:///:memory:"])
def test_in_memory_database_cannot_be_backed_up(url, tmp_path):
    from app.errors import InvalidInput

    with pytest.raises(InvalidInput, match="not an SQLite file"):
        backup_database(url, tmp_path / "x.db")


def test_a_uri_filename_is_not_taken_for_a_file() -> None:
    # SQLite reads "file:..." as a URI (an in-memory database, a read-only mode); taken for a
    # path, a restore would write a new file literally named "file:wayfinder.db?mode=memory".
    from app.errors import InvalidInput

    with pytest.raises(InvalidInput, match="not an SQLite file"):
        sqlite_file("sqlite:///file:wayfinder.db?mode=memory&uri=true")
    assert sqlite_file("sqlite:///data/wayfinder.db") == Path("data/wayfinder.db")


def test_restore_refuses_while_another_process_has_the_database_open(settings_factory, tmp_path, monkeypatch, capsys):
    import subprocess
    import sys

    settings = settings_factory()
    live = _file_of(settings)
    backup = tmp_path / "copy.db"
    backup_database(settings.database_url, backup)
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", settings.database_url)
    before = hashlib.sha256(live.read_bytes()).hexdigest()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import sqlite3, sys, time; c = sqlite3.connect(sys.argv[1]); c.execute('SELECT 1').fetchall(); "
                "print('open', flush=True); time.sleep(60)"
            ),
            str(live),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "open"
        assert main(["restore", str(backup)]) == 2
        err = capsys.readouterr().err
        assert f"process(es) {holder.pid}" in err and "stop it first" in err
        assert hashlib.sha256(live.read_bytes()).hexdigest() == before
    finally:
        holder.kill()
        holder.wait(10)
    assert main(["restore", str(backup)]) == 0


def test_restore_refuses_a_head_database_missing_a_table(settings_factory, tmp_path: Path, monkeypatch, capsys) -> None:
    """At the head revision yet without one of its tables (dropped by hand, a half-made
    copy): restoring it would leave a server failing on every request that needs it."""
    settings = settings_factory()
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", settings.database_url)
    partial = _wayfinder_db(tmp_path / "partial.db")
    with closing(sqlite3.connect(partial)) as connection, connection:
        connection.execute("DROP TABLE walk_keyframes")
    before = _sha256(_file_of(settings))
    assert main(["restore", str(partial)]) == 2
    assert "is not a Wayfinder database (missing table(s): walk_keyframes)" in capsys.readouterr().err
    assert _sha256(_file_of(settings)) == before


def test_restore_removes_the_replaced_databases_write_ahead_log(
    settings_factory, tmp_path: Path, monkeypatch, capsys
) -> None:
    """A -wal left beside the live file (a crash) belongs to the database being replaced;
    were it kept, SQLite would replay its pages onto the restored file."""
    settings = settings_factory()
    live = _file_of(settings)
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", settings.database_url)
    backup = tmp_path / "blank.db"
    backup_database(settings.database_url, backup)
    wal = Path(f"{live}-wal")
    connection = sqlite3.connect(live)
    try:
        connection.execute("PRAGMA journal_mode=WAL")
        connection.execute("PRAGMA wal_autocheckpoint=0")
        with connection:
            connection.execute("INSERT INTO buildings (name, created_at) VALUES ('Stale', CURRENT_TIMESTAMP)")
        stale = wal.read_bytes()
    finally:
        connection.close()
    wal.write_bytes(stale)
    assert main(["restore", str(backup)]) == 0
    capsys.readouterr()
    assert not wal.exists()
    with closing(sqlite3.connect(live)) as connection:
        assert connection.execute("SELECT count(*) FROM buildings").fetchone()[0] == 0
