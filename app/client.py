"""The HTTP side of a client of a running Wayfinder (the CLI's ``--url`` mode and
``wayfinder eval --url``): the connection, and reading an answer or its error."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import httpx

__all__ = ["connect", "HttpError", "checked", "error_detail"]

#: Seconds for an answer (a batch upload of photos takes long) and for the connection.
READ_TIMEOUT_S, CONNECT_TIMEOUT_S = 300.0, 10.0


def connect(url: str, token: str | None = None) -> httpx.Client:
    """A client of the server at ``url`` that sends ``token`` as its bearer token when given."""
    import httpx

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(
        base_url=url.rstrip("/"), headers=headers, timeout=httpx.Timeout(READ_TIMEOUT_S, connect=CONNECT_TIMEOUT_S)
    )


class HttpError(Exception):
    """An error answer: ``HTTP <status>: <detail>``."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status


def checked(response: Any) -> Any:
    """The JSON body of ``response`` (None when empty), or ``HttpError`` for an error answer."""
    if response.status_code >= 400:
        raise HttpError(response.status_code, error_detail(response))
    return response.json() if response.content else None


def error_detail(response: Any) -> str:
    """The ``detail`` (or ``error``) of an error answer, or the start of its text
    when the body is not JSON. ``response`` is an ``httpx.Response``."""
    try:
        body = response.json()
    except ValueError:
        return response.text[:200]
    if not isinstance(body, dict):  # a proxy's or another service's JSON, not ours
        return response.text[:200]
    return str(body.get("detail") or body.get("error"))
