import csv
import json
import socket
import threading
import time
from pathlib import Path

import pytest
import uvicorn
from sqlalchemy import func, select

from app.cli import CliError, main
from app.cli.inputs import import_rows
from app.main import create_app
from app.models import Image
from tests.conftest import ADMIN_TOKEN, graph_for
from tests.utils import scenes

TAGS = ["hall", "lift", "cafe"]


def write_dataset(root: Path, views: int = 2) -> tuple[Path, Path]:
    (root / "images").mkdir(parents=True)
    rows = []
    for p, tag in enumerate(TAGS):
        for i, image in enumerate(scenes.sequence(scenes.place_texture(200 + p), 50 * p, views)):
            path = root / "images" / f"{tag}_{i + 1}.jpg"
            path.write_bytes(scenes.encode_jpeg(image))
            rows.append({"path": f"images/{path.name}", "tag": tag, "walk": f"{tag}-walk", "frame": i + 1})
    manifest = root / "manifest.csv"
    with manifest.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["path", "tag", "walk", "frame"])
        writer.writeheader()
        writer.writerows(rows)
    graph = root / "graph.json"
    graph.write_text(json.dumps(graph_for(TAGS)))
    return manifest, graph


def count_images(session_factory) -> int:
    with session_factory() as session:
        return session.scalar(select(func.count(Image.id)))


def test_local_import_twice_then_train(tmp_path, database_factory, monkeypatch, capsys):
    manifest, graph = write_dataset(tmp_path / "data")
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    assert main(["import", "Tower", str(manifest), "--graph", str(graph), "--batch", "4"]) == 0
    assert "6 stored, 0 already there" in capsys.readouterr().err
    assert main(["import", "Tower", str(manifest)]) == 0
    assert "0 stored, 6 already there" in capsys.readouterr().err
    assert main(["train", "Tower", "--vocabulary-size", "40"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["n_images"] == 6 and result["vocabulary_size"] == 40 and result["version"] == 1

    from app.config import Settings
    from app.db import create_engine_from_settings, create_session_factory

    engine = create_engine_from_settings(Settings())
    assert count_images(create_session_factory(engine)) == 6
    engine.dispose()


def test_manifest_paths_must_stay_inside(tmp_path):
    manifest, _ = write_dataset(tmp_path / "data", views=1)
    outside = tmp_path / "secret.jpg"
    outside.write_bytes(b"x")
    (tmp_path / "data" / "images" / "link.jpg").symlink_to(outside)
    for path in [str(outside), "../secret.jpg", "images/link.jpg"]:
        bad = tmp_path / "data" / "bad.csv"
        bad.write_text(f"path,tag\n{path},hall\n")
        with pytest.raises(CliError, match="allow-outside"):
            import_rows(bad)
        assert len(import_rows(bad, allow_outside=True)) == 1
    missing = tmp_path / "data" / "missing.csv"
    missing.write_text("path,tag\nimages/nope.jpg,hall\n")
    with pytest.raises(CliError, match="no such file"):
        import_rows(missing)
    assert len(import_rows(manifest)) == 3


def test_unknown_tags_without_graph_fail_cleanly(tmp_path, database_factory, monkeypatch, capsys):
    manifest, graph = write_dataset(tmp_path / "data", views=1)
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    # A new building needs its graph, or every tag would be unknown: nothing is created.
    assert main(["import", "Tower", str(manifest)]) == 2
    assert "no building named 'Tower'; pass --graph" in capsys.readouterr().err
    assert _building_names() == []
    # An existing building, and a new graph that lacks a tag: refused before the graph is replaced.
    small = tmp_path / "small.json"
    small.write_text(json.dumps(graph_for(TAGS[:2])))
    assert main(["import", "Tower", str(manifest), "--graph", str(graph)]) == 0
    capsys.readouterr()
    extra = tmp_path / "data" / "more.csv"
    extra.write_text("path,tag\nimages/cafe_1.jpg,cafe\n")
    assert main(["import", "Tower", str(extra), "--graph", str(small)]) == 2
    assert "1 manifest tag(s) are not the nodes of" in capsys.readouterr().err


def test_a_graph_without_the_manifest_tags_creates_no_building(tmp_path, database_factory, monkeypatch, capsys):
    """Once the building was created and its graph stored before the tags were compared."""
    manifest, _ = write_dataset(tmp_path / "data", views=1)
    small = tmp_path / "small.json"
    small.write_text(json.dumps(graph_for(TAGS[:2])))
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    assert main(["import", "Tower", str(manifest), "--graph", str(small)]) == 2
    assert "1 manifest tag(s) are not the nodes of" in capsys.readouterr().err
    assert _building_names() == []


def test_manifest_text_problems(tmp_path):
    manifest, _ = write_dataset(tmp_path / "data", views=1)
    folder = manifest.parent
    bom = folder / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + manifest.read_bytes())  # a spreadsheet's export
    assert [r.tag for r in import_rows(bom)] == [r.tag for r in import_rows(manifest)]
    latin = folder / "latin.csv"
    latin.write_bytes(b"path,tag\nimages/hall_1.jpg,caf\xe9\n")
    with pytest.raises(CliError, match="latin.csv: not UTF-8 text"):
        import_rows(latin)
    nul = folder / "nul.csv"
    nul.write_bytes(b"path,tag\nimages/hall_1.jpg\x00x,hall\n")
    with pytest.raises(CliError, match="nul.csv line 2: the path holds a NUL"):
        import_rows(nul)
    twice = folder / "twice.csv"
    twice.write_text("path,tag\nimages/hall_1.jpg,hall\nimages/lift_1.jpg,lift\n./images/hall_1.jpg,lift\n")
    with pytest.raises(CliError, match="twice.csv line 4: './images/hall_1.jpg' is also on line 2"):
        import_rows(twice)
    same = folder / "same.csv"
    same.write_text("path,tag\nimages/hall_1.jpg,hall\nimages/hall_1.jpg,hall\n")
    assert len(import_rows(same)) == 2  # the same row twice is only a duplicate


@pytest.mark.parametrize(
    "argv,says",
    [
        (["serve", "--port", "99999"], "argument --port: 99999 is outside 0..65535"),
        (["train", "Tower", "--vocabulary-size", "-5"], "argument --vocabulary-size: -5 is outside 2..200000"),
        (["import", "Tower", "m.csv", "--vocabulary-size", "x"], "argument --vocabulary-size: 'x' is not an integer"),
    ],
)
def test_bad_arguments_are_usage_errors(argv, says, capsys):
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    assert stopped.value.code == 2 and says in capsys.readouterr().err


def test_an_unreadable_segments_file_is_reported(tmp_path, database_factory, monkeypatch, capsys):
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    video = tmp_path / "walk.mp4"
    video.write_bytes(b"not read")
    assert main(["walk", str(video), "--building", "Tower", "--segments", str(tmp_path / "nope.json")]) == 2
    assert "nope.json: cannot read the segments: No such file or directory" in capsys.readouterr().err
    latin = tmp_path / "latin.json"
    latin.write_bytes(b"[\xe9]")
    assert main(["walk", str(video), "--building", "Tower", "--segments", str(latin)]) == 2
    assert "latin.json: not UTF-8 text" in capsys.readouterr().err


@pytest.mark.parametrize(
    "name,value,says",
    [
        ("WAYFINDER_CORS_ORIGINS", "http://a.example", "a list setting takes JSON"),
        ("WAYFINDER_JOB_STALE_S", "inf", "job_stale_s"),
        ("WAYFINDER_DATABASE_URL", "postgresql", "is not a database URL"),
        ("WAYFINDER_DATABASE_URL", "sqlite:////no/such/folder/w.db", "folder /no/such/folder does not exist"),
    ],
)
def test_bad_settings_stop_the_cli_with_one_message(name, value, says, monkeypatch, capsys):
    monkeypatch.setenv(name, value)
    assert main(["coverage", "1"]) == 2
    err = capsys.readouterr().err
    assert "invalid configuration" in err and says in err and "Traceback" not in err


def _building_names() -> list[str]:
    from app.config import Settings
    from app.db import create_engine_from_settings, create_session_factory, migrate_to_head
    from app.services import buildings

    settings = Settings()
    migrate_to_head(settings.database_url)  # the import may have stopped before it did
    engine = create_engine_from_settings(settings)
    try:
        with create_session_factory(engine)() as session:
            return [building.name for building in buildings.list_buildings(session)]
    finally:
        engine.dispose()


@pytest.mark.parametrize(
    "content,says",
    [
        (
            '{"nodes": [{"tag": "hall", "name": "Hall"},',
            "graph.json:1:44: the graph is not valid JSON: Expecting value",
        ),
        (
            '{"nodes": [{"tag": "hall", "name": "Hall"}], "edges": [{"from": "hall", "to": "lift", "steps": "many"}]}',
            "graph.json: invalid graph: edges.0.steps: Input should be a valid integer",
        ),
        ("[1, 2]", "graph.json: invalid graph: graph: Input should be a valid dictionary"),
        ('{"nodes": [{"tag": "hall", "name": " "}]}', "graph.json: invalid graph: nodes[0]: name must be a non-empty"),
        (None, "graph.json: cannot read the graph: No such file or directory"),
    ],
)
def test_a_bad_graph_file_is_reported_before_anything_is_created(
    tmp_path, database_factory, monkeypatch, capsys, content, says
):
    """Once a JSON syntax error or a missing file was a traceback, a schema error "invalid
    configuration", and the building was created before the graph was read."""
    manifest, _ = write_dataset(tmp_path / "data", views=1)
    graph = tmp_path / "graph.json"
    if content is not None:
        graph.write_text(content)
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    assert main(["import", "Tower", str(manifest), "--graph", str(graph)]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err and "configuration" not in err
    assert _building_names() == []


def test_a_missing_manifest_is_reported(tmp_path, database_factory, monkeypatch, capsys):
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    assert main(["import", "Tower", str(tmp_path / "nope.csv")]) == 2
    assert "nope.csv: cannot read the manifest: No such file or directory" in capsys.readouterr().err


def test_building_references(tmp_path, database_factory, monkeypatch):
    from app.cli.local import LocalBackend
    from app.db import session_scope
    from app.errors import NotFound
    from app.services import buildings

    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    local = LocalBackend()
    try:
        with session_scope(local.session_factory) as session:
            first, named = buildings.create_building(session, "Tower").id, buildings.create_building(session, "2024").id
        assert local.building(str(first), create=False) == first
        assert local.building("2024", create=False) == named  # no building has id 2024
        # "²" is a digit to str.isdigit, and int() refused it with a ValueError
        with pytest.raises(CliError, match="no building named '²'"):
            local.building("²", create=False)
        with pytest.raises(NotFound):
            local.building("77", create=False)
    finally:
        local.close()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_import_and_train_against_a_server(tmp_path, settings_factory, capsys):
    manifest, graph = write_dataset(tmp_path / "data")
    port = _free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings_factory()), host="127.0.0.1", port=port, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        url = f"http://127.0.0.1:{port}"
        args = ["import", "Remote", str(manifest), "--graph", str(graph), "--url", url, "--token", ADMIN_TOKEN]
        assert main(args + ["--batch", "5"]) == 0
        assert "6 stored" in capsys.readouterr().err
        assert main(args + ["--train", "--vocabulary-size", "30"]) == 0
        captured = capsys.readouterr()
        assert "0 stored, 6 already there" in captured.err
        assert json.loads(captured.out.strip().splitlines()[-1])["version"] == 1
        assert main(["train", "Remote", "--url", url, "--token", "wrong"]) == 2
        assert "401" in capsys.readouterr().err
    finally:
        server.should_exit = True
        thread.join(20)


def test_argument_bounds_are_inclusive() -> None:
    """--vocabulary-size takes exactly POST /train's 2..200000 and --port 0..65535: the
    edges themselves are valid, one step past them is a usage error."""
    from app.cli import build_parser

    parser = build_parser()
    for size in (2, 200_000):
        assert parser.parse_args(["train", "T", "--vocabulary-size", str(size)]).vocabulary_size == size
    for port in (0, 65535):
        assert parser.parse_args(["serve", "--port", str(port)]).port == port


@pytest.mark.parametrize(
    "argv,says",
    [
        (["train", "Tower", "--vocabulary-size", "1"], "argument --vocabulary-size: 1 is outside 2..200000"),
        (["train", "Tower", "--vocabulary-size", "200001"], "argument --vocabulary-size: 200001 is outside 2..200000"),
    ],
)
def test_argument_bounds_one_past_the_edge_are_usage_errors(argv: list[str], says: str, capsys) -> None:
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    assert stopped.value.code == 2 and says in capsys.readouterr().err


def test_argument_combinations_are_refused_before_any_work(
    tmp_path: Path, database_factory, monkeypatch, capsys
) -> None:
    """--batch 0 would never upload (1 is the smallest batch), and an incremental training
    keeps its vocabulary, so a size for it is a mistake to name, not to ignore."""
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    manifest, graph = write_dataset(tmp_path / "data", views=1)
    assert main(["import", "Tower", str(manifest), "--graph", str(graph), "--batch", "0"]) == 2
    assert "--batch must be at least 1" in capsys.readouterr().err
    assert _building_names() == []
    assert main(["import", "Tower", str(manifest), "--graph", str(graph), "--batch", "1"]) == 0
    capsys.readouterr()
    assert main(["train", "Tower", "--mode", "incremental", "--vocabulary-size", "40"]) == 2
    assert "--vocabulary-size applies to a full training" in capsys.readouterr().err


def test_walk_folder_frames_are_chosen_by_suffix_in_any_case(tmp_path: Path) -> None:
    """A camera's IMG_0001.JPG is a frame as much as a.jpg; other files are not, and the
    frames go in name order."""
    import argparse

    from app.cli.inputs import walk_inputs

    folder = tmp_path / "frames"
    folder.mkdir()
    for name in ("b.png", "A.JPG", "c.Jpeg", "notes.txt"):
        (folder / name).write_bytes(b"x")
    args = argparse.Namespace(
        path=folder, propose=False, tag="hall", segments=None, name=None, steps=None, step_length=None
    )
    inputs = walk_inputs(args)
    assert inputs.video is None and inputs.segments is None
    assert [name for name, _ in inputs.frames] == ["A.JPG", "b.png", "c.Jpeg"]


def test_manifest_rows_need_a_tag_and_one_file_one_frame(tmp_path: Path) -> None:
    """A row without a tag is refused by line; the same file twice with the same tag but
    another walk or frame is ambiguous (stored once, which order?) and refused too."""
    manifest, _ = write_dataset(tmp_path / "data", views=1)
    for name, text, refusal in [
        ("untagged.csv", "path,tag\nimages/hall_1.jpg, \n", "untagged.csv line 2: empty tag"),
        (
            "frames.csv",
            "path,tag,frame\nimages/hall_1.jpg,hall,1\nimages/hall_1.jpg,hall,2\n",
            "frames.csv line 3: 'images/hall_1.jpg' is also on line 2",
        ),
    ]:
        (manifest.parent / name).write_text(text)
        with pytest.raises(CliError, match=refusal):
            import_rows(manifest.parent / name)


def _write_split_manifest(root: Path) -> tuple[Path, Path]:
    """The dataset of ``write_dataset`` with a split column: each place's first view is
    gallery, its second query."""
    manifest, graph = write_dataset(root, views=2)
    with manifest.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        row["split"] = "gallery" if row["frame"] == "1" else "query"
    with manifest.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["path", "tag", "walk", "frame", "split"])
        writer.writeheader()
        writer.writerows(rows)
    return manifest, graph


def test_import_takes_one_split_and_warns_when_it_would_take_several(
    tmp_path: Path, database_factory, monkeypatch, capsys
) -> None:
    """Importing a manifest with a gallery and a query split whole maps the query photos
    too: that is said, and --split takes one."""
    manifest, graph = _write_split_manifest(tmp_path / "data")
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    assert main(["import", "Gallery", str(manifest), "--graph", str(graph), "--split", "gallery"]) == 0
    err = capsys.readouterr().err
    assert "3 stored, 0 already there" in err and "warning" not in err
    assert main(["import", "Everything", str(manifest), "--graph", str(graph)]) == 0
    err = capsys.readouterr().err
    assert "6 stored" in err
    assert "has the splits 'gallery', 'query' and every row is imported; pass --split" in err
    assert main(["import", "Nothing", str(manifest), "--graph", str(graph), "--split", "test"]) == 2
    assert "no row has split 'test' (its splits: 'gallery', 'query')" in capsys.readouterr().err
    assert sorted(_building_names()) == ["Everything", "Gallery"]


def test_a_manifest_beside_its_images_folder_says_to_pass_allow_outside(
    tmp_path: Path, database_factory, monkeypatch, capsys
) -> None:
    """A manifest kept in its own folder (lists/) names images in ../images: refused, with
    the option that accepts it, and that option exists and does."""
    write_dataset(tmp_path / "data", views=1)
    (tmp_path / "data" / "lists").mkdir()
    manifest = tmp_path / "data" / "lists" / "manifest.csv"
    manifest.write_text("path,tag\n../images/hall_1.jpg,hall\n")
    graph = tmp_path / "data" / "graph.json"
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    assert main(["import", "Tower", str(manifest), "--graph", str(graph)]) == 2
    err = capsys.readouterr().err
    assert "manifest.csv line 2: '../images/hall_1.jpg' leads outside" in err
    assert "pass --allow-outside to accept it" in err
    assert _building_names() == []
    assert main(["import", "Tower", str(manifest), "--graph", str(graph), "--allow-outside"]) == 0
    assert "1 stored" in capsys.readouterr().err


def test_a_header_only_manifest_creates_no_building(tmp_path: Path, database_factory, monkeypatch, capsys) -> None:
    """Once it created an empty building and reported 0 stored."""
    manifest = tmp_path / "empty.csv"
    manifest.write_text("path,tag,walk\n")
    graph = tmp_path / "graph.json"
    graph.write_text(json.dumps(graph_for(["hall"])))
    monkeypatch.setenv("WAYFINDER_DATABASE_URL", database_factory("cli"))
    assert main(["import", "Tower", str(manifest), "--graph", str(graph)]) == 2
    assert "empty.csv: no image rows, only a header: nothing to import" in capsys.readouterr().err
    assert _building_names() == []


def test_every_option_has_a_help_text_and_shows_its_default(capsys) -> None:
    import argparse

    from app.cli import build_parser

    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, command in commands.choices.items():
        for action in command._actions:
            assert action.help and action.help.strip(), f"wayfinder {name} {action.dest}"
    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    shown = " ".join(capsys.readouterr().out.split())
    assert "address to listen on" in shown and "(default: 127.0.0.1)" in shown
    assert "TCP port to listen on" in shown and "(default: 8000)" in shown
    with pytest.raises(SystemExit):
        main(["import", "--help"])
    shown = " ".join(capsys.readouterr().out.split())
    assert "(default: 16)" in shown and "(default: None)" not in shown and "(default: False)" not in shown


def test_serve_keeps_query_strings_out_of_the_access_log(tmp_path: Path) -> None:
    """A query string is not written to the log by `wayfinder serve`: a secret put in a URL
    under any name, and a token the app refuses (400) as well."""
    import os
    import subprocess
    import sys

    import httpx

    port = _free_port()
    env = {
        **os.environ,
        "WAYFINDER_DATABASE_URL": f"sqlite:///{tmp_path / 'serve.db'}",
        "WAYFINDER_ADMIN_TOKEN": ADMIN_TOKEN,
        "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
    }
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        server = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(port)], env=env, stdout=out, stderr=out
        )
        try:
            deadline = time.monotonic() + 120
            while True:
                try:
                    answer = httpx.get(f"http://127.0.0.1:{port}/health?key=s3cret-in-the-url", timeout=5)
                    break
                except httpx.TransportError:
                    assert server.poll() is None and time.monotonic() < deadline, log.read_text()
                    time.sleep(0.2)
            assert answer.status_code == 200
            refused = httpx.get(f"http://127.0.0.1:{port}/v1/nothing-here?token=s3cret-in-the-url", timeout=5)
            assert refused.status_code == 400, refused.text
        finally:
            server.terminate()
            server.wait(30)
    text = log.read_text()
    assert '"GET /health HTTP/1.1" 200' in text, text
    assert '"GET /v1/nothing-here HTTP/1.1" 400' in text, text
    assert "s3cret" not in text and "token=" not in text and "key=" not in text


def test_the_access_log_filter_keeps_every_other_part_of_the_line() -> None:
    import logging

    from app.cli.serve import QueryFreeAccessLog

    record = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("1.2.3.4:5", "GET", "/a?b=c", "1.1", 200),
        None,
    )
    assert QueryFreeAccessLog().filter(record)
    assert record.getMessage() == '1.2.3.4:5 - "GET /a HTTP/1.1" 200'
    plain = logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1, "started %s", ("?",), None)
    assert QueryFreeAccessLog().filter(plain) and plain.getMessage() == "started ?"
