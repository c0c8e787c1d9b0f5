import struct
import zlib

import pytest
from sqlalchemy import func, select

from app.models import MAX_WALK_ORDER, Image, ImageFeatures
from tests.utils import scenes


def png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` pixels, with no pixel data."""
    ihdr = struct.pack(">II", width, height) + bytes([8, 0, 0, 0, 0])
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk + b"\x00" * 64


def jpeg(seed: int = 1) -> bytes:
    return scenes.encode_jpeg(scenes.place_texture(seed))


@pytest.fixture
def building(app_client, admin_headers):
    building_id = app_client.post("/v1/buildings", json={"name": "Img"}, headers=admin_headers).json()["id"]
    document = {"nodes": [{"tag": "lobby", "name": "Lobby"}, {"tag": "cafe", "name": "Cafe"}], "edges": []}
    assert app_client.put(f"/v1/buildings/{building_id}/graph", json=document, headers=admin_headers).status_code == 200
    return building_id


def upload(client, headers, building_id, files, **data):
    parts = [("files", (name, content, "application/octet-stream")) for name, content in files]
    return client.post(
        f"/v1/buildings/{building_id}/images", files=parts, data={"tag": "lobby", **data}, headers=headers
    )


def stored_count(client) -> tuple[int, int]:
    with client.app.state.session_factory() as session:
        return (
            session.scalar(select(func.count(Image.id))),
            session.scalar(select(func.count(ImageFeatures.image_id))),
        )


def test_upload_list_content_delete(app_client, admin_headers, building):
    first, second = jpeg(1), scenes.encode_png(scenes.place_texture(2))
    response = upload(app_client, admin_headers, building, [("a.jpg", first), ("b.png", second)], walk="w1", order="7")
    assert response.status_code == 201, response.text
    images = response.json()["images"]
    assert [(i["tag"], i["walk"], i["order"], i["duplicate"]) for i in images] == [
        ("lobby", "w1", 7, False),
        ("lobby", "w1", 8, False),
    ]
    assert all(i["keypoints"] > 100 for i in images)

    listed = app_client.get(f"/v1/buildings/{building}/images", headers=admin_headers).json()["images"]
    assert [i["id"] for i in listed] == [i["id"] for i in images]
    assert listed[1]["content_type"] == "image/png" and (listed[0]["width"], listed[0]["height"]) == (640, 480)
    assert "content" not in listed[0] and len(listed[0]["sha256"]) == 64
    assert app_client.get(f"/v1/buildings/{building}/images?tag=cafe", headers=admin_headers).json() == {"images": []}
    assert app_client.get(f"/v1/buildings/{building}/images?tag=nowhere", headers=admin_headers).status_code == 404

    content = app_client.get(f"/v1/buildings/{building}/images/{images[0]['id']}/content", headers=admin_headers)
    assert content.status_code == 200
    assert content.content == first and content.headers["content-type"] == "image/jpeg"

    assert (
        app_client.delete(f"/v1/buildings/{building}/images/{images[0]['id']}", headers=admin_headers).status_code
        == 204
    )
    assert (
        app_client.get(f"/v1/buildings/{building}/images/{images[0]['id']}/content", headers=admin_headers).status_code
        == 404
    )
    assert stored_count(app_client) == (1, 1)
    info = app_client.get(f"/v1/buildings/{building}", headers=admin_headers).json()
    assert info["image_count"] == 1


def test_duplicates_return_the_stored_image(app_client, admin_headers, building):
    data = jpeg(3)
    first = upload(app_client, admin_headers, building, [("a.jpg", data)]).json()["images"][0]
    again = upload(app_client, admin_headers, building, [("copy.jpg", data), ("copy2.jpg", data)])
    assert again.status_code == 201
    assert [(i["id"], i["duplicate"]) for i in again.json()["images"]] == [(first["id"], True), (first["id"], True)]
    assert again.json()["images"][0]["keypoints"] == first["keypoints"]
    assert stored_count(app_client) == (1, 1)
    within = upload(app_client, admin_headers, building, [("x.jpg", jpeg(4)), ("y.jpg", jpeg(4))])
    assert [i["duplicate"] for i in within.json()["images"]] == [False, True]
    assert stored_count(app_client) == (2, 2)


@pytest.mark.parametrize(
    "name,content,status,words",
    [
        ("empty.jpg", b"", 422, "empty"),
        ("corrupt.jpg", jpeg(5)[:400], 422, "corrupt"),
        ("garbage.jpg", b"\xff\xd8\xff\xe0" + b"\x00\x01" * 50, 422, "JPEG"),
        ("notes.txt", b"these are my notes, not a photo", 422, "not a JPEG or PNG"),
        ("bomb.png", png_header(30000, 30000), 413, "30000x30000"),
    ],
)
def test_bad_files_are_refused_and_named(app_client, admin_headers, building, name, content, status, words):
    response = upload(app_client, admin_headers, building, [(name, content)])
    assert response.status_code == status, response.text
    assert name in response.json()["detail"] and words in response.json()["detail"]
    # The code a client branches on: a bad photo (retake it) is not a generic bad request.
    assert response.json()["error"] == {422: "invalid_image", 413: "payload_too_large"}[status]
    assert stored_count(app_client) == (0, 0)


def test_one_bad_file_stores_nothing(app_client, admin_headers, building):
    response = upload(
        app_client, admin_headers, building, [("good1.jpg", jpeg(6)), ("bad.jpg", b"nope"), ("good2.jpg", jpeg(7))]
    )
    assert response.status_code == 422
    assert "bad.jpg" in response.json()["detail"]
    assert stored_count(app_client) == (0, 0)


def test_limits_give_413(settings_factory, make_client, admin_headers):
    settings = settings_factory(max_upload_bytes=20_000, max_files_per_request=2, max_request_bytes=300_000)
    with make_client(settings) as client:
        building_id = client.post("/v1/buildings", json={"name": "L"}, headers=admin_headers).json()["id"]
        client.put(
            f"/v1/buildings/{building_id}/graph", json={"nodes": [{"tag": "lobby", "name": "L"}]}, headers=admin_headers
        )
        small = scenes.encode_jpeg(scenes.place_texture(8, (160, 120)), quality=50)
        assert len(small) < 20_000
        big = jpeg(9)
        assert len(big) > 20_000
        too_big = upload(client, admin_headers, building_id, [("small.jpg", small), ("big.jpg", big)])
        assert too_big.status_code == 413
        assert "big.jpg" in too_big.json()["detail"]
        too_many = upload(client, admin_headers, building_id, [(f"{i}.jpg", small) for i in range(3)])
        assert too_many.status_code == 413
        huge = upload(client, admin_headers, building_id, [("huge.jpg", b"\xff" * 400_000)])
        assert huge.status_code == 413
        assert stored_count(client) == (0, 0)
        ok = upload(client, admin_headers, building_id, [("small.jpg", small)])
        assert ok.status_code == 201


def test_unknown_tag_building_image_and_missing_fields(app_client, admin_headers, building):
    unknown_tag = upload(app_client, admin_headers, building, [("a.jpg", jpeg(10))], tag="roof")
    assert unknown_tag.status_code == 404 and "'roof'" in unknown_tag.json()["detail"]
    unknown_building = upload(app_client, admin_headers, 999, [("a.jpg", jpeg(10))])
    assert unknown_building.status_code == 404 and "building 999" in unknown_building.json()["detail"]
    assert app_client.get("/v1/buildings/999/images", headers=admin_headers).status_code == 404
    missing_image = app_client.delete(f"/v1/buildings/{building}/images/12345", headers=admin_headers)
    assert missing_image.status_code == 404
    assert missing_image.json()["detail"] == f"image 12345 does not exist in building {building}"
    for method in ("get", "delete"):  # the building is what is missing, and the answer says so
        path = "/v1/buildings/999/images/1" + ("/content" if method == "get" else "")
        answer = getattr(app_client, method)(path, headers=admin_headers)
        assert answer.status_code == 404 and answer.json()["detail"] == "building 999 does not exist"
    no_files = app_client.post(f"/v1/buildings/{building}/images", data={"tag": "lobby"}, headers=admin_headers)
    assert no_files.status_code == 422 and "files" in no_files.json()["detail"]
    no_tag = app_client.post(
        f"/v1/buildings/{building}/images", files=[("files", ("a.jpg", jpeg(10), "image/jpeg"))], headers=admin_headers
    )
    assert no_tag.status_code == 422 and "tag" in no_tag.json()["detail"]
    bad_order = upload(app_client, admin_headers, building, [("a.jpg", jpeg(10))], order="first")
    assert bad_order.status_code == 422
    assert stored_count(app_client) == (0, 0)


def test_images_of_the_serving_index_can_be_deleted(trained_building):
    # The index keeps serving from memory and says so; tests/api/test_incremental.py
    # covers the incremental training that drops the image and the restart.
    client, building_id, info = trained_building
    image_id = info.images[info.tags[0]][0]
    response = client.delete(f"/v1/buildings/{building_id}/images/{image_id}", headers=info.headers)
    assert response.status_code == 204
    index = client.get(f"/v1/buildings/{building_id}", headers=info.headers).json()["index"]
    assert index["state"] == "ready" and "1 images of the serving index were deleted" in index["reason"]


def test_chunked_uploads_without_length_are_refused(app_client, admin_headers, building):
    def body():
        yield b"--x\r\n"

    response = app_client.post(
        f"/v1/buildings/{building}/images",
        content=body(),
        headers={**admin_headers, "Content-Type": "multipart/form-data; boundary=x"},
    )
    assert response.status_code == 411
    assert response.json()["error"] == "length_required"


def test_the_last_file_of_an_upload_must_stay_within_the_largest_order(app_client, admin_headers, building):
    # File i is stored at order + i; past the bound the building could no longer be exported.
    files = [("a.jpg", jpeg(1)), ("b.jpg", jpeg(2))]
    over = upload(app_client, admin_headers, building, files, order=str(MAX_WALK_ORDER))
    assert over.status_code == 422 and f"{MAX_WALK_ORDER + 1}" in over.json()["detail"]
    assert stored_count(app_client) == (0, 0)
    fits = upload(app_client, admin_headers, building, files, order=str(MAX_WALK_ORDER - 1))
    assert fits.status_code == 201 and [i["order"] for i in fits.json()["images"]] == [
        MAX_WALK_ORDER - 1,
        MAX_WALK_ORDER,
    ]
    assert app_client.get(f"/v1/buildings/{building}/export", headers=admin_headers).status_code == 200


def test_the_same_bytes_uploaded_twice_at_once_store_one_image(settings_factory, admin_headers):
    import httpx

    from tests.utils.live import at_once, live_server

    photo = jpeg(21)
    with live_server(settings_factory()) as (url, app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id = admin.post("/v1/buildings", json={"name": "Twice"}, headers=admin_headers).json()["id"]
        admin.put(
            f"/v1/buildings/{building_id}/graph",
            json={"nodes": [{"tag": "lobby", "name": "Lobby"}]},
            headers=admin_headers,
        )
        answers = at_once(url, 3, lambda client: upload(client, admin_headers, building_id, [("a.jpg", photo)]))
        for answer in answers:
            assert answer.status_code in (201, 409), answer.text
            if answer.status_code == 409:
                assert "retry the request" in answer.json()["detail"]
        retry = upload(admin, admin_headers, building_id, [("a.jpg", photo)])
        assert retry.status_code == 201 and retry.json()["images"][0]["duplicate"] is True
        documented = admin.get("/openapi.json").json()["paths"]["/v1/buildings/{building_id}/images"]["post"]
        assert "409" in documented["responses"]  # the race's answer, which the phone app's schema lacked
    with app.state.session_factory() as session:
        assert session.scalar(select(func.count(Image.id))) == 1


def test_two_deletes_of_one_image_at_once_answer_204_and_404(settings_factory, admin_headers):
    import httpx

    from tests.utils.live import at_once, live_server

    with live_server(settings_factory()) as (url, _app), httpx.Client(base_url=url, timeout=60) as admin:
        building_id = admin.post("/v1/buildings", json={"name": "Deleted twice"}, headers=admin_headers).json()["id"]
        admin.put(
            f"/v1/buildings/{building_id}/graph",
            json={"nodes": [{"tag": "lobby", "name": "Lobby"}]},
            headers=admin_headers,
        )
        for seed in range(3):
            image_id = upload(admin, admin_headers, building_id, [("a.jpg", jpeg(40 + seed))]).json()["images"][0]["id"]
            answers = at_once(
                url,
                2,
                lambda client: client.delete(f"/v1/buildings/{building_id}/images/{image_id}", headers=admin_headers),
            )
            # PostgreSQL answered 204 twice: the ORM's delete warns, and goes on, when it matches no row.
            assert sorted(a.status_code for a in answers) == [204, 404], [a.text for a in answers]
