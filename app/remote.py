"""Helpers for clients that talk to a running Wayfinder over HTTP (the CLI's
``--url`` mode and ``wayfinder eval --url``)."""

from __future__ import annotations

from typing import Any

__all__ = ["error_detail"]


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
