"""client.error_detail: the message of an error answer, whatever its body."""

from __future__ import annotations

import httpx
import pytest

from app.client import error_detail


@pytest.mark.parametrize(
    "body, expected",
    [
        (b'{"error": "not_found", "detail": "building 9 does not exist"}', "building 9 does not exist"),
        (b'{"error": "overloaded"}', "overloaded"),
        (b"<html>502 Bad Gateway</html>", "<html>502 Bad Gateway</html>"),
        (b'["upstream", "list"]', '["upstream", "list"]'),
        (b'"a string"', '"a string"'),
        (b"null", "null"),
    ],
)
def test_error_detail_reads_our_errors_and_shows_anything_else_as_text(body, expected):
    assert error_detail(httpx.Response(502, content=body)) == expected
