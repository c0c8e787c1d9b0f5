"""Tokens are never logged or echoed, CORS is off unless configured, and the admin
surface really is closed to anyone without the token."""

from __future__ import annotations

import logging

import pytest

from app.db import create_engine_from_url
from tests.conftest import ADMIN_TOKEN
from tests.utils import crafted, scenes

WRONG_TOKEN = "guess-0123456789-not-the-token"


def _all_admin_routes(app) -> list[tuple[str, str]]:
    """Every admin operation in the OpenAPI document, with ids filled in (not the phone app's
    routes: localize, route, journeys and the directory, open unless a client token is set)."""
    routes = []
    for path, operations in app.openapi()["paths"].items():
        phone_route = path.endswith(("/localize", "/route", "/places")) or path == "/v1/directory"
        if not path.startswith("/v1/") or phone_route or "/journeys" in path:
            continue
        for method in operations:
            routes.append(
                (method.upper(), path.replace("{building_id}", "1").replace("{image_id}", "1").replace("{job_id}", "1"))
            )
    return routes


def test_every_admin_route_refuses_a_wrong_token_without_echoing_it(app_client, caplog):
    caplog.set_level(logging.DEBUG)
    routes = _all_admin_routes(app_client.app)
    assert len(routes) >= 10
    for method, path in routes:
        for headers in ({}, {"Authorization": f"Bearer {WRONG_TOKEN}"}, {"Authorization": WRONG_TOKEN}):
            response = app_client.request(method, path, headers=headers)
            assert response.status_code == 401, (method, path, response.status_code, response.text)
            assert WRONG_TOKEN not in response.text and ADMIN_TOKEN not in response.text
            assert response.headers["WWW-Authenticate"] == "Bearer"
    assert WRONG_TOKEN not in caplog.text and ADMIN_TOKEN not in caplog.text


def test_tokens_are_neither_logged_nor_stored(app_client, admin_headers, settings_factory, caplog):
    caplog.set_level(logging.DEBUG)
    created = app_client.post("/v1/buildings", json={"name": "Audited"}, headers=admin_headers)
    assert created.status_code == 201
    app_client.post("/v1/buildings", json={"name": "Nope"}, headers={"Authorization": f"Bearer {WRONG_TOKEN}"})
    assert ADMIN_TOKEN not in caplog.text and WRONG_TOKEN not in caplog.text
    engine = create_engine_from_url(settings_factory().database_url)
    with engine.connect() as connection:
        rows = [
            tuple(row)
            for row in connection.exec_driver_sql("SELECT route, method, actor, outcome_status FROM audit_log")
        ]
    engine.dispose()
    # The refused request is a log line, not a row (tests/api/test_audit.py).
    assert rows == [("/v1/buildings", "POST", "admin", 201)]
    assert not any(ADMIN_TOKEN in str(row) or WRONG_TOKEN in str(row) for row in rows)
    assert ADMIN_TOKEN not in repr(app_client.app.state.settings)


def test_cors_is_off_unless_configured(settings_factory, make_client):
    preflight = {"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"}
    with make_client(settings_factory()) as client:
        response = client.options("/v1/buildings", headers=preflight)
        assert "access-control-allow-origin" not in response.headers
        response = client.get("/health", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in response.headers
    with make_client(settings_factory(cors_origins=["https://app.example"])) as client:
        allowed = client.options("/v1/buildings", headers={**preflight, "Origin": "https://app.example"})
        assert allowed.headers.get("access-control-allow-origin") == "https://app.example"
        refused = client.options("/v1/buildings", headers=preflight)
        assert "access-control-allow-origin" not in refused.headers


@pytest.mark.parametrize("token", [None, ""])
def test_an_unset_admin_token_locks_the_admin_api(settings_factory, make_client, token):
    with make_client(settings_factory(admin_token=token)) as client:
        for presented in ("", "None", "null"):
            response = client.get("/v1/buildings", headers={"Authorization": f"Bearer {presented}"})
            assert response.status_code == 401


def _png_bomb(width: int, height: int) -> bytes:
    """A tiny PNG whose header claims ``width x height`` pixels (a decompression bomb)."""
    import struct
    import zlib

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")
    )


def test_pixel_bombs_are_refused_from_the_header_on_both_upload_routes(trained_building):
    client, building_id, info = trained_building
    bomb = _png_bomb(60_000, 60_000)
    assert len(bomb) < 200
    upload = client.post(
        f"/v1/buildings/{building_id}/images",
        headers=info.headers,
        data={"tag": "place-0"},
        files=[("files", ("bomb.png", bomb, "image/png"))],
    )
    assert upload.status_code == 413 and "bomb.png" in upload.json()["detail"]
    assert "pixels" in upload.json()["detail"]
    query = client.post(f"/v1/buildings/{building_id}/localize", files={"image": ("bomb.png", bomb, "image/png")})
    assert query.status_code == 413 and "pixels" in query.json()["detail"]


def test_an_empty_client_token_leaves_the_phone_routes_open(settings_factory, make_client, admin_headers):
    # WAYFINDER_CLIENT_TOKEN= (a compose file's ${VAR:-}) is no token, not one nobody can match.
    with make_client(settings_factory(client_token="")) as client:
        building_id = client.post("/v1/buildings", json={"name": "Open"}, headers=admin_headers).json()["id"]
        client.put(
            f"/v1/buildings/{building_id}/graph", json={"nodes": [{"tag": "a", "name": "A"}]}, headers=admin_headers
        )
        response = client.get(f"/v1/buildings/{building_id}/route", params={"from": "a", "to": "a"})
        assert response.status_code == 200, response.text


def test_the_thread_pool_holds_every_waiting_localize_request(settings_factory, make_client):
    import anyio.to_thread

    from app.main import THREADS_BESIDE_LOCALIZE

    settings = settings_factory(cpu_workers=2, max_queue_depth=100)
    with make_client(settings) as client:
        tokens = client.portal.call(lambda: anyio.to_thread.current_default_thread_limiter().total_tokens)
    assert tokens >= 2 + 100 + THREADS_BESIDE_LOCALIZE


@pytest.mark.parametrize(
    "path, token",
    [("/v1/buildings/1/images", None), ("/v1/buildings/1/images", "wrong"), ("/v1/buildings/1/localize", None)],
)
def test_a_request_without_its_token_is_refused_before_its_body_is_read(settings_factory, make_client, path, token):
    import anyio

    from app.models import AuditLog

    with make_client(settings_factory(client_token="phone-token-" + "y" * 20)) as client:
        reads: list[int] = []
        sent: list[dict] = []
        body = b"x" * 1_000_000

        async def receive() -> dict:
            reads.append(1)
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(message: dict) -> None:
            sent.append(message)

        headers = [(b"content-type", b"multipart/form-data; boundary=b"), (b"content-length", str(len(body)).encode())]
        if token:
            headers.append((b"authorization", f"Bearer {token}".encode()))
        scope = {
            "type": "http",
            "method": "POST",
            "path": path,
            "raw_path": path.encode(),
            "query_string": b"",
            "headers": headers,
            "client": ("127.0.0.1", 1),
            "server": ("testserver", 80),
            "scheme": "http",
            "http_version": "1.1",
            "root_path": "",
            "app": client.app,
        }
        anyio.run(client.app, scope, receive, send)
        assert sent[0]["status"] == 401 and reads == []
        with client.app.state.session_factory() as session:
            audited = [(row.method, row.actor, row.outcome_status) for row in session.query(AuditLog)]
        assert audited == []  # a refused request costs no database write


def test_an_admin_mutation_that_fails_unexpectedly_is_audited_as_a_500(settings_factory, admin_headers):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.models import AuditLog

    app = create_app(settings_factory())

    def fails() -> None:
        raise RuntimeError("a bug")

    app.add_api_route("/v1/buildings/{building_id}/fails", fails, methods=["POST"])
    with TestClient(app, raise_server_exceptions=False) as client:
        response = client.post("/v1/buildings/1/fails", headers=admin_headers)
        assert response.status_code == 500 and response.json()["error"] == "internal_error"
        with client.app.state.session_factory() as session:
            audited = [(row.method, row.actor, row.outcome_status) for row in session.query(AuditLog)]
    assert audited == [("POST", "admin", 500)]


def test_a_jpeg_hiding_a_huge_frame_header_is_refused_on_both_upload_routes(trained_building):
    client, building_id, info = trained_building
    bomb = crafted.hidden_frame_jpeg()
    upload = client.post(
        f"/v1/buildings/{building_id}/images",
        headers=info.headers,
        data={"tag": "place-0"},
        files=[("files", ("bomb.jpg", bomb, "image/jpeg"))],
    )
    assert upload.status_code == 422, upload.text
    assert "bomb.jpg" in upload.json()["detail"] and "FF 00" in upload.json()["detail"]
    query = client.post(f"/v1/buildings/{building_id}/localize", files={"image": ("bomb.jpg", bomb, "image/jpeg")})
    assert query.status_code == 422 and "FF 00" in query.json()["detail"]
    lie = crafted.lying_jpeg(7000, 7000)
    query = client.post(f"/v1/buildings/{building_id}/localize", files={"image": ("lie.jpg", lie, "image/jpeg")})
    assert query.status_code == 422 and "ends before the 7000x7000 frame" in query.json()["detail"]


CLIENT_TOKEN = "phone-token-" + "z" * 20
#: Authorization values and whether they carry the token ``{t}``: RFC 7235 and 6750, the
#: scheme in any case, one or more spaces, a token without whitespace.
_AUTHORIZATION_FORMS = [
    ("Bearer {t}", True),
    ("Bearer  {t}", True),
    ("Bearer   {t}", True),
    ("bearer {t}", True),
    ("BEARER {t}", True),
    ("Bearer {t} trailing", False),
    ("Bearer\t{t}", False),
    ("Bearer{t}", False),
    ("Basic {t}", False),
    ("{t}", False),
    ("Bearer ", False),
]


@pytest.mark.parametrize("form, carries", _AUTHORIZATION_FORMS)
def test_every_route_kind_reads_the_authorization_header_one_way(settings_factory, make_client, form, carries):
    jpeg = scenes.encode_jpeg(scenes.place_texture(2))
    with make_client(settings_factory(client_token=CLIENT_TOKEN)) as client:
        good = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        building = client.post("/v1/buildings", json={"name": "One way"}, headers=good).json()["id"]
        graph = {"nodes": [{"tag": "a", "name": "A"}, {"tag": "b", "name": "B"}], "edges": []}
        assert client.put(f"/v1/buildings/{building}/graph", json=graph, headers=good).status_code == 200
        doomed = client.post("/v1/buildings", json={"name": "Doomed"}, headers=good).json()["id"]
        admin = {"Authorization": form.format(t=ADMIN_TOKEN)}
        phone = {"Authorization": form.format(t=CLIENT_TOKEN)}
        answers = {
            "admin GET": client.get("/v1/buildings", headers=admin),
            "admin POST": client.post("/v1/buildings", json={"name": "Made"}, headers=admin),
            "admin PUT": client.put(f"/v1/buildings/{building}/graph", json=graph, headers=admin),
            "admin DELETE": client.delete(f"/v1/buildings/{doomed}", headers=admin),
            "localize": client.post(
                f"/v1/buildings/{building}/localize", files={"image": ("q.jpg", jpeg, "image/jpeg")}, headers=phone
            ),
            "route": client.get(f"/v1/buildings/{building}/route", params={"from": "a", "to": "a"}, headers=phone),
        }
    refused = {kind: response.status_code == 401 for kind, response in answers.items()}
    assert refused == dict.fromkeys(answers, not carries), {k: r.status_code for k, r in answers.items()}


@pytest.mark.parametrize("parameter", ["token", "access_token", "Access_Token", "%61ccess_token"])
@pytest.mark.parametrize("method, path", [("GET", "/v1/buildings"), ("POST", "/v1/buildings"), ("GET", "/health")])
def test_a_token_in_the_query_string_is_refused_and_named(app_client, admin_headers, parameter, method, path):
    response = app_client.request(
        method, f"{path}?{parameter}={ADMIN_TOKEN}", json={"name": "X"}, headers=admin_headers
    )
    assert response.status_code == 400, response.text
    named = parameter.replace("%61", "a")
    assert response.json()["error"] == "bad_request" and repr(named) in response.json()["detail"]
    assert ADMIN_TOKEN not in response.text
    # Other query parameters are the routes' own.
    assert app_client.get("/v1/buildings?tokens=1", headers=admin_headers).status_code == 200
