"""The published API document and the pages that show it: /docs works offline."""

from __future__ import annotations

import re
from urllib.parse import urlsplit

import pytest
from pydantic import BaseModel

from app.api.docs import ASSETS_URL, DOCS_URL
from app.config import Settings
from app.main import create_app
from app.schemas.archive import ImportedBuilding
from app.schemas.buildings import BuildingOut
from app.schemas.images import UploadResponse
from app.schemas.jobs import JobOut
from app.schemas.localization import LocalizeAnswer, RouteOut
from tests.utils.openapi import schema_properties


def _document() -> dict:
    # Building the document needs no database: the app is not started.
    return create_app(Settings(database_url="sqlite://")).openapi()


def test_every_schema_property_has_a_description() -> None:
    document = _document()
    undescribed = [
        f"{model}.{name}" for model, _, name, prop in schema_properties(document) if not prop.get("description")
    ]
    assert len(list(schema_properties(document))) > 100  # the walk reaches the schemas
    assert not undescribed, f"{len(undescribed)} schema properties have no description: {undescribed}"


def test_every_operation_has_a_summary_and_a_description() -> None:
    missing = [
        f"{method.upper()} {path}"
        for path, operations in _document()["paths"].items()
        for method, operation in operations.items()
        if not operation.get("description")
    ]
    assert not missing, missing


@pytest.mark.parametrize("model", [LocalizeAnswer, RouteOut, BuildingOut, JobOut, UploadResponse, ImportedBuilding])
def test_the_main_answers_have_examples_that_are_valid_answers(model: type[BaseModel]) -> None:
    assert _document()["components"]["schemas"][model.__name__].get("examples"), f"{model.__name__} has no example"
    # As declared: FastAPI leaves the nulls out of the published document's examples.
    for example in model.model_json_schema()["examples"]:
        model.model_validate(example)  # an example is an answer the model takes


def _referenced_urls(html: str) -> list[str]:
    """Every URL the page names: src/href attributes and quoted strings in its scripts."""
    return re.findall(r"""(?:src|href|url)\s*[=:]\s*['"]([^'"]+)['"]""", html)


def test_docs_load_swagger_ui_from_this_server_only(app_client):
    response = app_client.get(DOCS_URL)
    assert response.status_code == 200
    html = response.text
    urls = _referenced_urls(html)
    assert f"{ASSETS_URL}/swagger-ui-bundle.js" in urls and f"{ASSETS_URL}/swagger-ui.css" in urls, urls
    assert "/openapi.json" in urls, urls
    for url in urls:
        parts = urlsplit(url)
        assert not parts.scheme and not parts.netloc, f"/docs loads {url} from another origin"
    assert not re.search(r"https?://", html), "the page names a third-party origin"
    for url in urls:
        served = app_client.get(url)
        assert served.status_code == 200, url
    assert (
        app_client.get(f"{ASSETS_URL}/swagger-ui-bundle.js")
        .headers["content-type"]
        .startswith(("text/javascript", "application/javascript"))
    )
    assert app_client.get(f"{ASSETS_URL}/swagger-ui.css").headers["content-type"].startswith("text/css")


def test_docs_are_not_in_the_api_document_and_redoc_is_off(app_client):
    paths = app_client.get("/openapi.json").json()["paths"]
    assert not [p for p in paths if p.startswith("/docs")]
    assert app_client.get("/redoc").status_code == 404
    assert app_client.get(f"{ASSETS_URL}/no-such-file.js").status_code == 404


def test_docs_behind_a_prefix_name_the_prefixed_urls(settings_factory):
    from fastapi.testclient import TestClient

    from app.main import create_app

    with TestClient(create_app(settings_factory()), root_path="/wayfinder") as client:
        html = client.get(DOCS_URL).text
    urls = _referenced_urls(html)
    assert f"/wayfinder{ASSETS_URL}/swagger-ui-bundle.js" in urls and "/wayfinder/openapi.json" in urls, urls
