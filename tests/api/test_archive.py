"""``GET /v1/buildings/{id}/export`` and ``POST /v1/buildings/import``: one portable zip per building.

A building trained in one app (its own SQLite file) is exported once for the module;
each test imports it into another app on another file, where image ids differ, and
the imported building must answer localize exactly as the original.
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
import zipfile
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.db import migrate_to_head
from app.main import create_app
from app.vision.map_index import MapIndex
from tests.conftest import ADMIN_TOKEN, TrainedBuilding, build_trained, graph_for
from tests.utils import scenes
from tests.utils.questions import probe_questions

HEADERS = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


@dataclass
class Source:
    building_id: int
    info: TrainedBuilding
    archive: bytes
    response_headers: dict[str, str]
    queries: list[list[tuple[str, tuple[str, bytes, str]]]]
    answers: list[dict]
    sha_of_id: dict[int, str]


def _queries(info) -> list:
    return probe_questions(info, seed=900)


def _answers(client: TestClient, building_id: int, queries, sha_of_id: dict[int, str]) -> list[dict]:
    """Localize answers without timings, with each match's image named by its sha256 (ids differ)."""
    answers = []
    for files in queries:
        response = client.post(f"/v1/buildings/{building_id}/localize", files=files)
        assert response.status_code == 200, response.text
        body = response.json()
        body.pop("timings_ms")
        for match in body["matches"]:
            match["image_id"] = sha_of_id[match["image_id"]]
        answers.append(body)
    return answers


def _sha_of_id(client: TestClient, building_id: int) -> dict[int, str]:
    images = client.get(f"/v1/buildings/{building_id}/images", headers=HEADERS).json()["images"]
    return {image["id"]: image["sha256"] for image in images}


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Source:
    url = f"sqlite:///{tmp_path_factory.mktemp('source') / 'source.db'}"
    migrate_to_head(url)
    with TestClient(create_app(Settings(database_url=url, admin_token=ADMIN_TOKEN))) as client:
        building_id, info = build_trained(client, HEADERS, name="Export Tower")
        sha_of_id = _sha_of_id(client, building_id)
        queries = _queries(info)
        answers = _answers(client, building_id, queries, sha_of_id)
        response = client.get(f"/v1/buildings/{building_id}/export", headers=HEADERS)
        assert response.status_code == 200, response.text
    return Source(building_id, info, response.content, dict(response.headers), queries, answers, sha_of_id)


@pytest.fixture
def target(settings_factory, make_client):
    """A second app on its own SQLite file; ``target(**settings)`` for other limits."""

    def make(**overrides):
        return make_client(settings_factory(**overrides))

    return make


def _import(client: TestClient, archive: bytes, **data) -> object:
    return client.post(
        "/v1/buildings/import", files={"archive": ("b.zip", archive, "application/zip")}, data=data, headers=HEADERS
    )


def _members(archive: bytes) -> tuple[dict, dict[str, bytes]]:
    with zipfile.ZipFile(io.BytesIO(archive)) as z:
        members = {name: z.read(name) for name in z.namelist()}
    return json.loads(members.pop("manifest.json")), members


def _zip(manifest: dict | bytes | None, members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as z:
        if manifest is not None:
            z.writestr("manifest.json", manifest if isinstance(manifest, bytes) else json.dumps(manifest))
        for name, data in members.items():
            z.writestr(name, data)
    return buffer.getvalue()


def _relisted(manifest: dict, members: dict[str, bytes]) -> dict:
    """The manifest with its ``files`` table recomputed, so only the intended fault remains."""
    manifest["files"] = {
        name: {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()} for name, data in members.items()
    }
    return manifest


def test_export_is_one_zip_with_manifest_images_features_and_index(source):
    assert source.response_headers["content-type"] == "application/zip"
    assert (
        source.response_headers["content-disposition"]
        == f'attachment; filename="wayfinder-building-{source.building_id}-export-tower.zip"'
    )
    manifest, members = _members(source.archive)
    assert manifest["format"] == "wayfinder.building" and manifest["format_version"] == 1
    assert manifest["building"]["name"] == "Export Tower"
    assert manifest["graph"] == {
        **graph_for(source.info.tags),
        "nodes": [{**n, "x": None, "y": None} for n in graph_for(source.info.tags)["nodes"]],
        "edges": [{**e, "via": "walk", "bidirectional": True} for e in graph_for(source.info.tags)["edges"]],
    }
    assert len(manifest["images"]) == 6
    for image in manifest["images"]:
        content = members[image["content"]]
        assert hashlib.sha256(content).hexdigest() == image["sha256"] == source.sha_of_id[image["source_id"]]
        assert image["content_type"] == "image/jpeg" and image["byte_size"] == len(content)
        kp = members[image["features"]["keypoints"]]
        assert len(kp) == 8 * image["features"]["n_keypoints"] > 0
    index = manifest["index"]
    assert index["version"] == 1 and index["n_images"] == 6 and index["image_key"] == "source_id"
    assert index["vocabulary"]["size"] == 50
    assert len(members[index["vocabulary"]["centroids"]]) == 50 * 128 * 4
    # The features are in the archive; the blob leaves out the keypoints and codes made from them.
    assert not MapIndex.carries_matching(members[index["blob"]])
    assert set(manifest["files"]) == set(members)
    for name, entry in manifest["files"].items():
        assert entry == {"size": len(members[name]), "sha256": hashlib.sha256(members[name]).hexdigest()}


def test_import_into_another_database_answers_localize_identically(source, target):
    with target() as client:
        # Another building first, so the imported images get other ids than in the source.
        other_id = client.post("/v1/buildings", json={"name": "Other"}, headers=HEADERS).json()["id"]
        client.put(f"/v1/buildings/{other_id}/graph", json=graph_for(["lobby"]), headers=HEADERS)
        files = [
            ("files", (f"o{i}.jpg", scenes.encode_jpeg(image), "image/jpeg"))
            for i, image in enumerate(scenes.sequence(scenes.place_texture(4), 1, 3))
        ]
        assert (
            client.post(
                f"/v1/buildings/{other_id}/images", files=files, data={"tag": "lobby"}, headers=HEADERS
            ).status_code
            == 201
        )

        response = _import(client, source.archive)
        assert response.status_code == 201, response.text
        body = response.json()
        assert body == {
            "id": body["id"],
            "name": "Export Tower",
            "image_count": 6,
            "node_count": 3,
            "index_version": 1,
            "vocabulary_size": 50,
            "source_name": "Export Tower",
        }
        new_id = body["id"]
        described = client.get(f"/v1/buildings/{new_id}", headers=HEADERS).json()
        assert described["index"]["state"] == "ready" and described["index"]["version"] == 1
        assert described["index"]["reason"] is None
        sha_of_id = _sha_of_id(client, new_id)
        assert set(sha_of_id.values()) == set(source.sha_of_id.values())
        old_id_of = {sha: image_id for image_id, sha in source.sha_of_id.items()}
        assert all(old_id_of[sha] != image_id for image_id, sha in sha_of_id.items()), (
            "the test needs every image to get another id than in the source"
        )
        assert _answers(client, new_id, source.queries, sha_of_id) == source.answers
        graph = client.get(f"/v1/buildings/{new_id}/graph", headers=HEADERS).json()
        assert [n["tag"] for n in graph["nodes"]] == source.info.tags
        route = client.get(f"/v1/buildings/{new_id}/route", params={"from": "place-0", "to": "place-2"})
        assert route.json()["total_steps"] == 21
        settings = client.app.state.settings

    # The stored (remapped) index is what a restart loads: still identical.
    with TestClient(create_app(settings)) as restarted:
        assert _answers(restarted, new_id, source.queries, sha_of_id) == source.answers


def test_name_clash_is_409_unless_a_new_name_is_given(source, target):
    with target() as client:
        assert _import(client, source.archive).status_code == 201
        clash = _import(client, source.archive)
        assert clash.status_code == 409, clash.text
        assert "Export Tower" in clash.json()["detail"]
        renamed = _import(client, source.archive, name="Export Tower (copy)")
        assert renamed.status_code == 201, renamed.text
        assert renamed.json()["name"] == "Export Tower (copy)"
        names = [b["name"] for b in client.get("/v1/buildings", headers=HEADERS).json()["buildings"]]
        assert names == ["Export Tower", "Export Tower (copy)"]
        # Same bytes in another building are not duplicates: each building owns its images.
        assert len(_sha_of_id(client, renamed.json()["id"])) == 6


def _tamper(source: Source) -> list[tuple[str, bytes, int, str]]:
    """(label, archive bytes, status, a fragment of the detail) for each kind of bad archive."""
    manifest, members = _members(source.archive)
    first = manifest["images"][0]
    cases: list[tuple[str, bytes, int, str]] = [
        ("not a zip", b"PK\x03\x04 certainly not a zip", 422, "not a readable zip")
    ]

    def case(label: str, status: int, fragment: str, edit: Callable[[dict, dict[str, bytes]], object]) -> None:
        m, z = json.loads(json.dumps(manifest)), dict(members)
        result = edit(m, z)
        cases.append((label, result if isinstance(result, bytes) else _zip(m, z), status, fragment))

    case("no manifest", 422, "'manifest.json' is missing", lambda m, z: _zip(None, z))
    case("manifest not JSON", 422, "not valid JSON", lambda m, z: _zip(b"{not json", z))
    case("unknown format version", 422, "unknown format_version 99", lambda m, z: m.update(format_version=99))
    case("other format", 422, "format must be 'wayfinder.building'", lambda m, z: m.update(format="tarball"))
    case("manifest without building", 422, "building: Field required", lambda m, z: m.pop("building"))
    case("parent path member", 422, "'../evil.txt'", lambda m, z: z.update({"../evil.txt": b"x"}))
    case("absolute path member", 422, "'/etc/passwd'", lambda m, z: z.update({"/etc/passwd": b"x"}))
    case(
        "manifest names a path outside",
        422,
        "not a safe relative member path",
        lambda m, z: m["images"][0].update(content="../../etc/passwd"),
    )
    case("member not listed", 422, "'extra.bin' is not listed", lambda m, z: z.update({"extra.bin": b"x"}))
    case("listed member missing", 422, "is missing", lambda m, z: z.__delitem__(first["content"]))

    def flip_byte(m: dict, z: dict[str, bytes]) -> None:
        data = bytearray(z[first["content"]])
        data[len(data) // 2] ^= 0xFF
        z[first["content"]] = bytes(data)

    case("image bytes changed", 422, "checksum mismatch", flip_byte)
    case("graph edge with zero steps", 422, "steps must be > 0", lambda m, z: m["graph"]["edges"][0].update(steps=0))
    case(
        "graph edge to an unknown tag",
        422,
        "unknown tag 'nowhere'",
        lambda m, z: m["graph"]["edges"][0].update(to="nowhere"),
    )
    case("image tag not in the graph", 422, "images[0]: tag 'attic'", lambda m, z: m["images"][0].update(tag="attic"))

    def drop_image(m: dict, z: dict[str, bytes]) -> None:
        gone = m["images"].pop(0)
        for name in (gone["content"], gone["features"]["keypoints"], gone["features"]["descriptors"]):
            z.pop(name)
        _relisted(m, z)

    case(
        "index refers to a missing image",
        422,
        f"image {first['source_id']} of the index has no stored features",
        drop_image,
    )

    def truncate_keypoints(m: dict, z: dict[str, bytes]) -> None:
        name = first["features"]["keypoints"]
        z[name] = z[name][:-8]
        _relisted(m, z)

    case("features disagree with n_keypoints", 422, "images[0].features", truncate_keypoints)

    def damage_blob(m: dict, z: dict[str, bytes]) -> None:
        z[m["index"]["blob"]] = b"garbage" * 10
        _relisted(m, z)

    case("index blob damaged", 422, "index blob is unreadable", damage_blob)

    def edit_blob(edit: Callable[[dict[str, np.ndarray]], None]) -> Callable[[dict, dict[str, bytes]], None]:
        # Reaches into MapIndex.to_bytes()'s npz layout to make parts that are each well-formed disagree.
        def apply(m: dict, z: dict[str, bytes]) -> None:
            with np.load(io.BytesIO(z[m["index"]["blob"]])) as npz:
                arrays = {key: npz[key] for key in npz.files}
            edit(arrays)
            buffer = io.BytesIO()
            np.savez(buffer, **arrays)
            z[m["index"]["blob"]] = buffer.getvalue()
            _relisted(m, z)

        return apply

    def edit_blob_meta(edit: Callable[[dict], None]) -> Callable[[dict, dict[str, bytes]], None]:
        def edit_meta(arrays: dict[str, np.ndarray]) -> None:
            meta = json.loads(arrays["meta"].tobytes())
            edit(meta)
            arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)

        return edit_blob(edit_meta)

    def word_past_the_vocabulary(arrays: dict[str, np.ndarray]) -> None:
        arrays["words"] = arrays["words"].copy()
        arrays["words"][0] = 50  # image 0's first word; the 50 words are 0..49

    case(
        "index has fewer tags than images",
        422,
        "index: 5 tags for 6 images",
        edit_blob_meta(lambda meta: meta["tags"].pop()),
    )
    case(
        "index tags disagree with the manifest",
        422,
        "is tagged 'place-2' in the index but 'place-0'",
        edit_blob_meta(lambda meta: meta["tags"].__setitem__(0, "place-2")),
    )
    case(
        "index word id past the vocabulary",
        422,
        "row 0 has word ids outside the 50-word vocabulary",
        edit_blob(word_past_the_vocabulary),
    )
    case(
        "index calibration unusable",
        422,
        "cannot answer a test query",
        edit_blob_meta(lambda meta: meta.update(calibration={"verified": 5, "unverified": 5})),
    )
    kp = first["features"]["keypoints"]
    case(
        "member larger than it declares",
        422,
        f"archive member '{kp}' is corrupt",
        lambda m, z: _lying_sizes(_zip(m, z), kp, len(z[kp]) - 8),
    )
    case(
        "member smaller than it declares",
        422,
        f"archive member '{kp}' holds",
        lambda m, z: _lying_sizes(_zip(m, z), kp, len(z[kp]) + 8),
    )
    return cases


def test_bad_archives_get_a_clear_4xx_and_store_nothing(source, target):
    with target() as client:
        for label, archive, status, fragment in _tamper(source):
            response = _import(client, archive)
            assert response.status_code == status, (label, response.text)
            assert fragment in response.json()["detail"], (label, response.json())
            assert client.get("/v1/buildings", headers=HEADERS).json()["buildings"] == [], label
        assert _import(client, source.archive).status_code == 201, "the untouched archive still imports"


def _lying_sizes(archive: bytes, name: str, declared: int) -> bytes:
    """``archive`` with the uncompressed size of member ``name`` rewritten to ``declared``
    in both its local header and its central directory entry."""
    data = bytearray(archive)
    with zipfile.ZipFile(io.BytesIO(archive)) as z:
        info = z.getinfo(name)
    struct.pack_into("<I", data, info.header_offset + 22, declared)
    position = data.find(b"PK\x01\x02")
    while position != -1:
        (name_length,) = struct.unpack_from("<H", data, position + 28)
        if data[position + 46 : position + 46 + name_length].decode() == name:
            struct.pack_into("<I", data, position + 24, declared)
            return bytes(data)
        position = data.find(b"PK\x01\x02", position + 4)
    raise AssertionError(f"{name} has no central directory entry")


def test_zip_bombs_and_oversized_members_are_refused_before_reading(source, target):
    manifest, members = _members(source.archive)
    # Room for the real archive expanded, not for a bomb.
    limit = sum(map(len, members.values())) + len(json.dumps(manifest)) + 100_000
    with target(max_request_bytes=limit, max_upload_bytes=20_000) as client:
        bomb = dict(members, **{"bomb.bin": bytes(4 * limit)})
        archive = _zip(_relisted(json.loads(json.dumps(manifest)), bomb), bomb)
        assert len(archive) < limit
        response = _import(client, archive)
        assert response.status_code == 413, response.text
        assert "uncompressed" in response.json()["detail"]

        response = _import(client, source.archive)
        assert response.status_code == 413, response.text
        assert "images/000000.jpg" in response.json()["detail"] and "20000" in response.json()["detail"]
        assert client.get("/v1/buildings", headers=HEADERS).json()["buildings"] == []


def test_untrained_building_round_trips_without_an_index(target):
    with target() as client:
        building_id = client.post("/v1/buildings", json={"name": "Draft"}, headers=HEADERS).json()["id"]
        client.put(f"/v1/buildings/{building_id}/graph", json=graph_for(["a", "b"]), headers=HEADERS)
        png = scenes.encode_png(scenes.view(scenes.place_texture(8), 2)[0])
        assert (
            client.post(
                f"/v1/buildings/{building_id}/images",
                files=[("files", ("a.png", png, "image/png"))],
                data={"tag": "a", "walk": "w", "order": "7"},
                headers=HEADERS,
            ).status_code
            == 201
        )
        exported = client.get(f"/v1/buildings/{building_id}/export", headers=HEADERS)
        manifest, members = _members(exported.content)
        assert manifest["index"] is None and manifest["images"][0]["content"] == "images/000000.png"
        response = _import(client, exported.content, name="Draft 2")
        assert response.status_code == 201, response.text
        assert response.json()["index_version"] is None
        new_id = response.json()["id"]
        images = client.get(f"/v1/buildings/{new_id}/images", headers=HEADERS).json()["images"]
        assert [(i["tag"], i["walk"], i["order"], i["content_type"]) for i in images] == [("a", "w", 7, "image/png")]
        assert client.get(f"/v1/buildings/{new_id}/images/{images[0]['id']}/content", headers=HEADERS).content == png
        localize = client.post(f"/v1/buildings/{new_id}/localize", files={"image": ("q.png", png, "image/png")})
        assert localize.status_code == 409 and localize.json()["error"] == "not_trained"


def test_export_and_import_need_the_admin_token_and_a_known_building(target):
    with target() as client:
        assert client.get("/v1/buildings/1/export").status_code == 401
        assert client.post("/v1/buildings/import", files={"archive": ("a.zip", b"x")}).status_code == 401
        missing = client.get("/v1/buildings/41/export", headers=HEADERS)
        assert missing.status_code == 404 and "41" in missing.json()["detail"]
        no_file = client.post("/v1/buildings/import", headers=HEADERS)
        assert no_file.status_code == 422 and "archive" in no_file.json()["detail"]


def _round_trip(settings: Settings, building_id: int, info: TrainedBuilding, target) -> None:
    """Export ``building_id``, import it as a copy, and compare the answers to its questions
    with the source's after a restart (which, as the import, leaves out images deleted since
    the training)."""
    queries = _queries(info)
    with TestClient(create_app(settings)) as source_client:
        before = _answers(source_client, building_id, queries, _sha_of_id(source_client, building_id))
        exported = source_client.get(f"/v1/buildings/{building_id}/export", headers=HEADERS)
        assert exported.status_code == 200, exported.text
    with target() as client:
        imported = _import(client, exported.content, name=f"copy of {building_id}")
        assert imported.status_code == 201, imported.text
        new_id = imported.json()["id"]
        assert _answers(client, new_id, queries, _sha_of_id(client, new_id)) == before


def test_a_building_whose_index_its_stored_features_do_not_rebuild_exports_and_imports(
    target, settings_factory, make_client, monkeypatch
):
    # Each of these exported an archive that no import accepted: an image deleted since the
    # training (still in the stored index); a tiny frame described again the map's way; the
    # features analysed again by a full training that has not finished.
    from dataclasses import replace

    from app.services import images
    from app.services.images import reanalyse

    settings = settings_factory()
    with make_client(settings) as client:
        deleted_id, deleted = build_trained(client, HEADERS, name="Deleted")
        gone = deleted.images["place-0"].pop()
        assert client.delete(f"/v1/buildings/{deleted_id}/images/{gone}", headers=HEADERS).status_code == 204
        mixed_id, mixed = build_trained(client, HEADERS, name="Mixed", sizes={"place-2": (160, 120)})
        assert client.app.state.registry.get(mixed_id).map_index.config["described_again"] == 2
        reanalysed_id, reanalysed = build_trained(client, HEADERS, name="Reanalysed")
        # As a server analysing at long side 480 would.
        with monkeypatch.context() as patched, client.app.state.session_factory() as session, session.begin():
            patched.setattr(images, "FEATURES", replace(images.FEATURES, long_side=480))
            assert reanalyse(session, settings, [i for ids in reanalysed.images.values() for i in ids]) == 6
    for building_id, info in ((deleted_id, deleted), (mixed_id, mixed), (reanalysed_id, reanalysed)):
        _round_trip(settings, building_id, info, target)


def test_an_index_config_that_reading_the_building_cannot_use_is_refused(source, target):
    manifest, members = _members(source.archive)
    with np.load(io.BytesIO(members["index/map_index.npz"]), allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}
    meta = json.loads(arrays["meta"].tobytes().decode())
    meta["config"]["update"] = "not an object"
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    members["index/map_index.npz"] = buffer.getvalue()
    with target() as client:
        response = _import(client, _zip(_relisted(manifest, members), members))
        assert response.status_code == 422 and "index" in response.json()["detail"]
        assert client.get("/v1/buildings", headers=HEADERS).status_code == 200
        assert client.get("/v1/buildings", headers=HEADERS).json()["buildings"] == []


def test_manifest_fields_that_disagree_with_the_archive_are_refused(source: Source, target) -> None:
    """Each fault leaves every member's size and sha256 in ``files`` right, so only the
    per-image checks can see it: a byte_size or sha256 that is not the image's (the row
    would store a wrong size or a hash that breaks duplicate detection), n_keypoints that
    the feature blobs do not hold, the same bytes twice, and a boolean format_version."""
    manifest, members = _members(source.archive)
    first = manifest["images"][0]

    def edited(edit: Callable[[dict], None]) -> bytes:
        m = json.loads(json.dumps(manifest))
        edit(m)
        return _zip(m, members)

    def twice(m: dict) -> None:
        m["images"].append({**m["images"][0], "source_id": max(i["source_id"] for i in m["images"]) + 1000})

    cases = [
        (
            "byte_size off by one",
            edited(lambda m: m["images"][0].update(byte_size=first["byte_size"] + 1)),
            "do not match its byte_size/sha256",
        ),
        (
            "sha256 of other bytes",
            edited(lambda m: m["images"][0].update(sha256=hashlib.sha256(b"other").hexdigest())),
            "do not match its byte_size/sha256",
        ),
        (
            "n_keypoints off by one",
            edited(lambda m: m["images"][0]["features"].update(n_keypoints=first["features"]["n_keypoints"] + 1)),
            "n_keypoints says",
        ),
        ("same bytes twice", edited(twice), "the same bytes as images[0]"),
        ("boolean format_version", edited(lambda m: m.update(format_version=True)), "unknown format_version True"),
    ]
    with target() as client:
        for label, archive, fragment in cases:
            response = _import(client, archive)
            assert response.status_code == 422, (label, response.text)
            assert fragment in response.json()["detail"], (label, response.json())
            assert client.get("/v1/buildings", headers=HEADERS).json()["buildings"] == [], label


def _with_blob_recipe(source: Source, edit: Callable[[dict], None]) -> bytes:
    """The source archive with the index blob's meta config edited and the manifest's sha256 fixed."""
    manifest, members = _members(source.archive)
    with np.load(io.BytesIO(members["index/map_index.npz"]), allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}
    meta = json.loads(arrays["meta"].tobytes().decode())
    edit(meta["config"])
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    members["index/map_index.npz"] = buffer.getvalue()
    return _zip(_relisted(manifest, members), members)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("sigma", "x"),  # SIFT_create fails on it: every localize was a 500
        ("min_long_side", 3000),  # every photo upscaled to 3000 px: seconds and hundreds of MB a request
        ("sigma", float("nan")),
        ("max_keypoints", -1),
        ("grid_step", 1),
        ("upright", "yes"),
    ],
)
def test_an_index_recipe_out_of_the_settings_bounds_is_refused_naming_the_field(source, target, field, value):
    archive = _with_blob_recipe(source, lambda config: config["features"].update({field: value}))
    with target() as client:
        response = _import(client, archive)
        assert response.status_code == 422, response.text
        assert f"index.blob.config.features.{field}" in response.json()["detail"], response.json()
        assert client.get("/v1/buildings", headers=HEADERS).json()["buildings"] == []


def test_an_image_recipe_out_of_bounds_is_refused_naming_the_image(source, target):
    manifest, members = _members(source.archive)
    manifest["images"][2]["features"]["config"]["long_side"] = 100_000
    with target() as client:
        response = _import(client, _zip(manifest, members))
        assert response.status_code == 422, response.text
        assert "images[2].features.config.long_side" in response.json()["detail"], response.json()
        assert client.get("/v1/buildings", headers=HEADERS).json()["buildings"] == []
