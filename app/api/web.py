"""The web clients: the phone page at ``/app/`` (``/`` leads there) and the mapper's page at
``/map/``, with their shared modules at ``/web/common/``, all plain files from ``app/web/``.

Every file goes out with a strict Content-Security-Policy (no inline script or style, no
third-party origin) and headers that keep the pages out of frames and referrers: the pages
only talk to this server's own REST API, as a native app would.
"""

from __future__ import annotations

import mimetypes
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException
from starlette.responses import Response
from starlette.types import Scope

__all__ = ["WEB_ROOT", "CONTENT_SECURITY_POLICY", "install_web"]

WEB_ROOT = Path(__file__).resolve().parent.parent / "web"

CONTENT_SECURITY_POLICY = "; ".join(
    [
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self'",
        # The camera's frames are drawn on a canvas and previewed from blob: and mediastream: URLs.
        "img-src 'self' data: blob:",
        "media-src 'self' blob: mediastream:",
        "connect-src 'self'",
        "worker-src 'self'",
        "manifest-src 'self'",
        "object-src 'none'",
        "base-uri 'none'",
        "form-action 'self'",
        "frame-ancestors 'none'",
    ]
)

SECURITY_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Permissions-Policy": "camera=(self), microphone=(self), accelerometer=(self), gyroscope=(self)",
    # Revalidated on every load (the ETag makes that cheap): a new release reaches phones at once.
    "Cache-Control": "no-cache",
}


class WebFiles(StaticFiles):
    """``StaticFiles`` that adds ``SECURITY_HEADERS`` to every answer, the 404s included."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        try:
            response: Response = await super().get_response(path, scope)
        except HTTPException as exc:
            code = "not_found" if exc.status_code == 404 else "method_not_allowed"
            response = JSONResponse({"error": code, "detail": f"{exc.detail}: {path}"}, exc.status_code)
        response.headers.update(SECURITY_HEADERS)
        return response


def install_web(app: FastAPI) -> None:
    """Mount the two pages and their shared modules, and lead ``/`` to the phone page."""
    mimetypes.add_type("application/manifest+json", ".webmanifest")
    mimetypes.add_type("text/javascript", ".js")
    app.mount("/app", WebFiles(directory=WEB_ROOT / "phone", html=True), name="phone-page")
    app.mount("/map", WebFiles(directory=WEB_ROOT / "map", html=True), name="mapper-page")
    app.mount("/web/common", WebFiles(directory=WEB_ROOT / "common"), name="web-common")

    @app.get("/", include_in_schema=False)
    async def phone_page() -> RedirectResponse:
        # Relative, so that it also leads the right way behind a proxy that adds a prefix.
        return RedirectResponse("app/", status_code=307, headers=SECURITY_HEADERS)
