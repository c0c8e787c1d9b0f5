"""The bad requests the schemathesis fuzz (bench/fuzz.py, tests/api/test_fuzz.py) found, as plain
tests; and answers never carrying tracebacks or the server's own paths.

Found: an id past the database's INTEGER range reached the driver (``OverflowError: Python int
too large to convert to SQLite INTEGER``) and came back as a 500; ids are now bounded to
1..2**31-1 (PostgreSQL's INTEGER) by ``app.api.params`` and anything else is a 422 naming the
parameter. And every 422 was documented as FastAPI's ``HTTPValidationError`` (``detail`` a list)
while the service answers ``{"error", "detail": str, "errors"}``; the routers now document
``ErrorBody``.
"""

from __future__ import annotations

import re

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.api.params import MAX_ID
from app.main import create_app
from tests.utils import scenes

HUGE = "59503988820237172736"  # > 2**64: what the fuzz sent
INTERNALS = re.compile(r"Traceback|File \"|line \d+, in|site-packages|\.py\b|/tmp/|/work/|OverflowError|sqlalchemy")


def _assert_clear_422(response, parameter: str) -> None:
    assert response.status_code == 422, response.text
    body = response.json()
    assert body["error"] == "invalid_request"
    assert parameter in body["detail"]
    assert INTERNALS.search(response.text) is None, response.text


@pytest.mark.parametrize(
    ("method", "path", "parameter"),
    [
        ("GET", "/v1/buildings/-32589158477190044731", "building_id"),
        ("DELETE", f"/v1/buildings/{HUGE}", "building_id"),
        ("GET", "/v1/buildings/3374171997708865241088/graph", "building_id"),
        ("GET", f"/v1/buildings/{HUGE}/images", "building_id"),
        ("GET", "/v1/buildings/1/images/531689973063852062932992/content", "image_id"),
        ("DELETE", "/v1/buildings/1/images/36893488147419103231", "image_id"),
        ("DELETE", "/v1/buildings/1/images/-911571890444746429886804923783315456", "image_id"),
        ("GET", f"/v1/jobs/{HUGE}", "job_id"),
        ("GET", f"/v1/buildings/{HUGE}/coverage", "building_id"),
        ("GET", f"/v1/buildings/{HUGE}/export", "building_id"),
        ("GET", "/v1/buildings/134265697283246756200448/route?from=floor3%2Flift&to=place-2", "building_id"),
    ],
)
def test_out_of_range_id_is_422_not_500(app_client, admin_headers, method, path, parameter):
    _assert_clear_422(app_client.request(method, path, headers=admin_headers), parameter)


def test_out_of_range_id_in_bodied_requests(app_client, admin_headers):
    graph = {"nodes": [{"tag": "a", "name": "A"}], "edges": []}
    _assert_clear_422(
        app_client.put("/v1/buildings/31659994101313069056/graph", json=graph, headers=admin_headers), "building_id"
    )
    _assert_clear_422(
        app_client.post("/v1/buildings/42358746902053896192/train", json={}, headers=admin_headers), "building_id"
    )
    _assert_clear_422(
        app_client.post("/v1/buildings/-20195722410440359108363345967164948480/train", headers=admin_headers),
        "building_id",
    )
    jpeg = scenes.encode_jpeg(scenes.place_texture(1))
    _assert_clear_422(
        app_client.post(
            f"/v1/buildings/{HUGE}/images",
            data={"tag": "a"},
            files=[("files", ("a.jpg", jpeg, "image/jpeg"))],
            headers=admin_headers,
        ),
        "building_id",
    )
    _assert_clear_422(
        app_client.post(f"/v1/buildings/{HUGE}/localize", files=[("images", ("q.jpg", jpeg, "image/jpeg"))]),
        "building_id",
    )


def test_id_bounds(app_client, admin_headers):
    # 2**31 would overflow PostgreSQL's INTEGER; the largest id that can exist is an ordinary 404.
    _assert_clear_422(app_client.get(f"/v1/buildings/{MAX_ID + 1}", headers=admin_headers), "building_id")
    _assert_clear_422(app_client.get("/v1/buildings/0", headers=admin_headers), "building_id")
    response = app_client.get(f"/v1/buildings/{MAX_ID}", headers=admin_headers)
    assert response.status_code == 404, response.text
    assert response.json()["error"] == "not_found"


def test_validation_error_matches_documented_422(app_client, admin_headers):
    """The fuzz's ST108: the 422 body must match what /openapi.json documents for 422."""
    response = app_client.get("/v1/buildings/null%2Cnull", headers=admin_headers)
    _assert_clear_422(response, "building_id")
    assert isinstance(response.json()["detail"], str)
    document = app_client.get("/openapi.json").json()
    assert "HTTPValidationError" not in str(document)
    for path, item in document["paths"].items():
        for method, operation in item.items():
            documented = operation["responses"].get("422")
            if documented is not None:
                ref = documented["content"]["application/json"]["schema"]["$ref"]
                assert ref.endswith("/ErrorBody"), (method, path, ref)


def test_malformed_json_answer_has_no_internals(app_client, admin_headers):
    response = app_client.post(
        "/v1/buildings", content=b'{"name": ', headers={**admin_headers, "Content-Type": "application/json"}
    )
    assert response.status_code == 422
    assert INTERNALS.search(response.text) is None, response.text


def test_undecodable_upload_answer_has_no_internals(app_client, admin_headers):
    building = app_client.post("/v1/buildings", json={"name": "B"}, headers=admin_headers).json()["id"]
    app_client.put(
        f"/v1/buildings/{building}/graph", json={"nodes": [{"tag": "a", "name": "A"}]}, headers=admin_headers
    )
    response = app_client.post(
        f"/v1/buildings/{building}/images",
        data={"tag": "a"},
        files=[("files", ("x.jpg", b"\xff\xd8\xff\xe0 not really a jpeg", "image/jpeg"))],
        headers=admin_headers,
    )
    assert response.status_code == 422, response.text
    assert INTERNALS.search(response.text) is None, response.text


def test_unexpected_error_answer_has_no_traceback_or_path(settings_factory):
    """A bug in a route must answer a generic 500 body: the exception's text (here a file path)
    and its traceback stay in the log."""
    app: FastAPI = create_app(settings_factory())

    @app.get("/v1/boom")
    def boom() -> None:
        raise RuntimeError(f"cannot open {__file__}")

    with TestClient(app, raise_server_exceptions=False) as client:
        response = client.get("/v1/boom")
    assert response.status_code == 500
    assert response.json() == {"error": "internal_error", "detail": "an unexpected error occurred"}
    assert INTERNALS.search(response.text) is None


def test_a_nul_character_in_stored_text_is_never_a_500(app_client, admin_headers):
    # PostgreSQL cannot store NUL in text (psycopg refuses it as a DataError, which was a 500);
    # SQLite keeps it. Either the text is stored or the answer is a 422 saying why.
    created = app_client.post("/v1/buildings", json={"name": "Nul\x00Tower"}, headers=admin_headers)
    assert created.status_code in (201, 422), created.text
    if created.status_code == 422:
        assert created.json()["error"] == "invalid_input" and "NUL" in created.json()["detail"]
        assert app_client.get("/v1/buildings", headers=admin_headers).json()["buildings"] == []
    building = app_client.post("/v1/buildings", json={"name": "Plain Tower"}, headers=admin_headers).json()["id"]
    graph = {"nodes": [{"tag": "hall\x00", "name": "Hall"}], "edges": []}
    response = app_client.put(f"/v1/buildings/{building}/graph", json=graph, headers=admin_headers)
    assert response.status_code in (200, 422), response.text
    assert INTERNALS.search(response.text) is None, response.text
