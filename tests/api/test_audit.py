"""The audit log: a mutation carried out always has its row, written in its own transaction;
a request without the admin token costs no database write; a 503 says when to retry."""

from __future__ import annotations

import logging

import pytest
from sqlalchemy import func, select

from app.db import create_engine_from_url
from app.models import AuditLog, Building
from tests.conftest import ON_POSTGRES

WRONG = {"Authorization": "Bearer guess-0123456789-not-the-token"}


def _count(client, model) -> int:
    with client.app.state.session_factory() as session:
        return int(session.scalar(select(func.count(model.id))) or 0)


def test_writes_without_the_admin_token_add_no_row_and_one_log_line(app_client, admin_headers, caplog):
    building = app_client.post("/v1/buildings", json={"name": "Target"}, headers=admin_headers).json()["id"]
    rows = _count(app_client, AuditLog)
    caplog.set_level(logging.WARNING, logger="app.audit")
    long_path = "/v1/buildings/" + "x" * 300
    requests = [
        ("POST", "/v1/buildings", {}),
        ("PUT", f"/v1/buildings/{building}/graph", WRONG),
        ("DELETE", f"/v1/buildings/{building}", {}),
        ("POST", long_path, WRONG),
    ]
    for i in range(300):
        method, path, headers = requests[i % len(requests)]
        response = app_client.request(method, path, headers=headers, json={"name": "Nope"})
        assert response.status_code == 401, response.text
    assert _count(app_client, AuditLog) == rows
    assert _count(app_client, Building) == 1
    # Aggregated: the first refusal is logged, the rest are counted until the next line.
    refused = [r for r in caplog.records if r.name == "app.audit" and "refused" in r.getMessage()]
    assert len(refused) == 1, [r.getMessage() for r in refused]
    assert "x" * 121 not in refused[0].getMessage()


def test_the_refused_writes_are_counted_in_the_next_line(caplog):
    from app.api.audit import RefusedWrites

    now = [0.0]
    refused = RefusedWrites(every_s=60.0, clock=lambda: now[0])
    caplog.set_level(logging.WARNING, logger="app.audit")
    for i in range(10):
        now[0] = float(i)
        refused.note("POST" if i % 2 else "DELETE", "/v1/buildings/1\nforged log line")
    now[0] = 61.0
    refused.note("PUT", "/v1/buildings")
    lines = [r.getMessage() for r in caplog.records if r.name == "app.audit"]
    assert len(lines) == 2 and refused.total == 11
    assert "DELETE 1" in lines[0] and "\n" not in lines[0]
    assert "in the last 61 s" in lines[1] and "DELETE 4, POST 5, PUT 1" in lines[1]


# A trigger stands in for the audit row's write failing: a full disk, to either database.
_FAILING_AUDIT = {
    "sqlite": [
        "CREATE TRIGGER audit_fails BEFORE INSERT ON audit_log "
        "BEGIN SELECT RAISE(ABORT, 'database or disk is full'); END"
    ],
    "postgresql": [
        "CREATE FUNCTION audit_fails() RETURNS trigger AS $$ BEGIN "
        "RAISE EXCEPTION 'no space left on device' USING ERRCODE = '53100'; END $$ LANGUAGE plpgsql",
        "CREATE TRIGGER audit_fails BEFORE INSERT ON audit_log FOR EACH ROW EXECUTE FUNCTION audit_fails()",
    ],
}


def test_a_mutation_whose_audit_row_cannot_be_written_is_not_carried_out(settings_factory, make_client, admin_headers):
    """Written in a transaction of its own after the answer, the row was lost while the
    mutation stayed (201, no row). In the mutation's transaction, both or neither."""
    settings = settings_factory()
    engine = create_engine_from_url(settings.database_url)
    with engine.begin() as connection:
        for statement in _FAILING_AUDIT[engine.dialect.name]:
            connection.exec_driver_sql(statement)
    engine.dispose()
    with make_client(settings) as client:
        response = client.post("/v1/buildings", json={"name": "Unaudited"}, headers=admin_headers)
        assert response.status_code == 507, response.text
        assert "nothing of this change was saved" in response.json()["detail"]
        assert _count(client, Building) == 0 and _count(client, AuditLog) == 0


def test_every_mutation_carried_out_has_its_row_and_a_failed_one_its_status(app_client, admin_headers):
    created = app_client.post("/v1/buildings", json={"name": "Audited"}, headers=admin_headers)
    building = created.json()["id"]
    graph = {
        "nodes": [{"tag": "a", "name": "A"}, {"tag": "b", "name": "B"}],
        "edges": [{"from": "a", "to": "b", "steps": 3}],
    }
    assert app_client.put(f"/v1/buildings/{building}/graph", json=graph, headers=admin_headers).status_code == 200
    bad = {"nodes": [{"tag": "a", "name": "A"}], "edges": [{"from": "a", "to": "z", "steps": 3}]}
    assert app_client.put(f"/v1/buildings/{building}/graph", json=bad, headers=admin_headers).status_code == 422
    assert app_client.delete(f"/v1/buildings/{building}", headers=admin_headers).status_code == 204
    with app_client.app.state.session_factory() as session:
        rows = session.execute(
            select(AuditLog.route, AuditLog.method, AuditLog.actor, AuditLog.outcome_status).order_by(AuditLog.id)
        ).all()
    assert [tuple(row) for row in rows] == [
        ("/v1/buildings", "POST", "admin", 201),
        ("/v1/buildings/{building_id}/graph", "PUT", "admin", 200),
        ("/v1/buildings/{building_id}/graph", "PUT", "admin", 422),
        ("/v1/buildings/{building_id}", "DELETE", "admin", 204),
    ]


@pytest.mark.skipif(ON_POSTGRES, reason="a read-only SQLite file stands in for an unavailable database")
def test_a_503_says_when_to_retry(settings_factory, make_client, admin_headers, tmp_path):
    settings = settings_factory()
    path = settings.database_url.removeprefix("sqlite:///")
    read_only = settings.model_copy(update={"database_url": f"sqlite:///file:{path}?mode=ro&uri=true"})
    with make_client(read_only) as client:
        response = client.post("/v1/buildings", json={"name": "Nowhere"}, headers=admin_headers)
        assert response.status_code == 503 and response.json()["error"] == "storage_unavailable", response.text
        assert int(response.headers["Retry-After"]) >= 1
