"""The pages as files: served with their security headers, ``/`` leading to the phone page,
and clean under axe-core."""

from __future__ import annotations

import httpx
import pytest

from app.api.web import CONTENT_SECURITY_POLICY
from tests.web.conftest import axe_violations


@pytest.mark.parametrize("path", ["/app/", "/map/"])
def test_pages_carry_a_strict_content_security_policy(served, path):
    response = httpx.get(served.url + path)
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/html")
    policy = response.headers["content-security-policy"]
    assert policy == CONTENT_SECURITY_POLICY
    assert "'unsafe-inline'" not in policy and "'unsafe-eval'" not in policy
    assert response.headers["x-content-type-options"] == "nosniff"


def test_the_root_leads_to_the_phone_page(served):
    response = httpx.get(served.url + "/", follow_redirects=False)
    assert response.status_code == 307
    assert response.headers["location"] == "app/"
    assert httpx.get(served.url + "/", follow_redirects=True).url.path == "/app/"


def test_a_missing_file_is_a_404_with_the_same_headers(served):
    response = httpx.get(served.url + "/app/no-such-file.js")
    assert response.status_code == 404
    assert response.headers["content-security-policy"] == CONTENT_SECURITY_POLICY


@pytest.mark.parametrize("path", ["/app/", "/map/"])
def test_each_page_passes_axe(served, new_page, path):
    page = new_page("phone")
    page.goto(served.url + path)
    assert axe_violations(page) == []
