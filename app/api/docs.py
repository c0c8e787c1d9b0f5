"""Swagger UI at ``/docs``, served from the installed ``swagger-ui-bundle-v2`` package.

FastAPI's own ``/docs`` loads Swagger UI's script and style from a CDN, so on a building's
offline network the page stays blank; here every file comes from this server. ReDoc is off:
no PyPI package ships it, and Swagger UI already shows the whole document.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from swagger_ui_bundle import swagger_ui_path

__all__ = ["DOCS_URL", "ASSETS_URL", "install_docs"]

DOCS_URL = "/docs"
#: Where Swagger UI's own files are served (``swagger-ui-bundle.js``, ``swagger-ui.css``, ...).
ASSETS_URL = "/docs/assets"


def install_docs(app: FastAPI) -> None:
    """Serve Swagger UI at ``DOCS_URL`` for ``app.openapi_url``, with no third-party origin.
    The app must be made with ``docs_url=None, redoc_url=None``."""
    app.mount(ASSETS_URL, StaticFiles(directory=str(swagger_ui_path)), name="docs-assets")

    @app.get(DOCS_URL, include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        # Behind a proxy that strips a prefix, every URL the page loads needs that prefix back.
        root = request.scope.get("root_path", "").rstrip("/")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - API",
            swagger_js_url=f"{root}{ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{root}{ASSETS_URL}/favicon-32x32.png",
            oauth2_redirect_url=None,
        )
