"""The FastAPI application: ``create_app(settings)``.

The lifespan sets the process up and opens the database (``app.runtime.open_job_process``:
numpy's BLAS threads, glibc keeping freed memory), loads the serving indexes, starts the
job runner, makes the cache of the buildings' graphs and exempts the startup objects from
the garbage collector (its pauses stalled the event loop; ``app/runtime.py``); everything
lives on ``app.state`` and is reached through ``app.deps``. Errors are turned into
``{"error", "detail"}`` here, and only here.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from urllib.parse import parse_qsl

import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api import ROUTERS
from app.api.admission import AdmissionGate, RateLimiter
from app.api.audit import AUDIT_STATE, PendingAudit, RefusedWrites, add_audit_row
from app.api.docs import install_docs
from app.api.web import install_web
from app.config import MULTIPART_MAX_PARTS, Settings
from app.db import session_scope
from app.deps import ADMIN_TOKEN_REQUIRED, CLIENT_TOKEN_REQUIRED, bearer_token, client_admitted, token_matches
from app.errors import BadRequest, Overloaded, PayloadTooLarge, StorageUnavailable, Unauthorized, WayfinderError
from app.runtime import exempt_startup_objects_from_gc, open_job_process, return_startup_objects_to_gc
from app.services.jobs import JobRunner
from app.services.localization import GraphCache

__all__ = ["create_app"]

log = logging.getLogger("app")

_MUTATING = {"POST", "PUT", "PATCH", "DELETE"}
#: Query parameters that carry a token: a URL is written to access logs and proxies' logs.
TOKEN_PARAMETERS = ("token", "access_token", "bearer", "authorization", "admin_token", "client_token")
#: anyio's threads kept for the routes other than the localize requests waiting for a
#: slot (anyio's own default for its whole pool).
THREADS_BESIDE_LOCALIZE = 40


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    process = open_job_process(settings)
    engine, session_factory, registry = process.engine, process.session_factory, process.registry
    await run_in_threadpool(registry.load_all, session_factory)
    runner: JobRunner | None = None
    if settings.run_jobs:
        runner = process.job_runner(in_server=True)
        runner.start()
    app.state.engine, app.state.session_factory = engine, session_factory
    app.state.registry, app.state.job_runner = registry, runner
    app.state.graphs = GraphCache()
    app.state.admission = AdmissionGate(settings.cpu_workers, settings.max_queue_depth)
    # A localize request waits for its gate slot on one of anyio's threads, which also run
    # every other sync route: with too few, requests past the queue would wait unseen
    # instead of getting their 503, and admin routes behind them.
    limiter = anyio.to_thread.current_default_thread_limiter()
    waiting = settings.cpu_workers + settings.max_queue_depth
    limiter.total_tokens = max(limiter.total_tokens, waiting + THREADS_BESIDE_LOCALIZE)
    app.state.rate_limiter = (
        RateLimiter(settings.localize_rate_per_minute, settings.localize_rate_burst)
        if settings.localize_rate_per_minute > 0
        else None
    )
    exempt_startup_objects_from_gc()
    try:
        yield
    finally:
        return_startup_objects_to_gc()
        if runner is not None:
            await run_in_threadpool(runner.stop)
        engine.dispose()


def _error_response(exc: WayfinderError) -> JSONResponse:
    headers: dict[str, str] = {}
    if isinstance(exc, (Overloaded, StorageUnavailable)) and exc.status_code in (429, 503):
        headers["Retry-After"] = str(exc.retry_after_s)
    if isinstance(exc, Unauthorized):
        headers["WWW-Authenticate"] = "Bearer"
    return JSONResponse(exc.to_body(), status_code=exc.status_code, headers=headers)


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(WayfinderError)
    async def wayfinder_error(request: Request, exc: WayfinderError) -> JSONResponse:
        return _error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = []
        for error in exc.errors():
            where = ".".join(str(part) for part in error.get("loc", ()) if part != "body") or "request"
            message = str(error.get("msg"))
            if "Expected UploadFile" in message:
                # A part without a filename reaches the route as text, not as a file.
                message = "expected a file, and this part came as text: give it a filename (curl: -F images=@photo.jpg)"
            problems.append(f"{where}: {message}")
        return JSONResponse(
            {
                "error": "invalid_request",
                "detail": "; ".join(problems),
                "errors": [
                    {"loc": list(e.get("loc", ())), "msg": e.get("msg"), "type": e.get("type")} for e in exc.errors()
                ],
            },
            status_code=422,
        )

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and str(exc.detail).startswith(("Too many files", "Too many fields")):
            # The multipart parser's own bound (1000 parts), a size limit like ours.
            return _error_response(
                PayloadTooLarge(
                    f"{exc.detail} Send at most {MULTIPART_MAX_PARTS} files in one request (a longer walk as a video)."
                )
            )
        if exc.status_code == 400 and str(exc.detail).startswith(
            ("Part exceeded maximum size", "Field exceeded maximum size")
        ):
            # The parser's bound on a text field (1 MB): photos travel as files, and our text
            # fields take at most a few hundred characters.
            return _error_response(
                PayloadTooLarge(
                    f"{exc.detail} A text form field is over the parser's 1 MB; fields such as destination, tests "
                    "and tag take at most 200 characters, and photos are sent as file parts."
                )
            )
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return JSONResponse(
            {"error": code, "detail": str(exc.detail)},
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse({"error": "internal_error", "detail": "an unexpected error occurred"}, status_code=500)


class BoundAndAudit:
    """Refuses a token in the query string (400: URLs are logged), bodies over
    ``max_request_bytes`` (413), chunked mutations (411) and uploads or localize requests
    without their bearer token (401) from the headers, before anything is read. An admin
    mutation gets its audit row (``app.api.audit``): in its own transaction when carried out,
    here once answered when it failed (a 500 included). A mutation without the admin token
    is only counted and logged (``refused``).

    Plain ASGI rather than ``@app.middleware("http")``: Starlette's ``BaseHTTPMiddleware``
    relays every request and response through its own streams and tasks, which cost
    each localize request about 0.4 ms (an ad-hoc timing of the server in process).
    """

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings
        self.refused = RefusedWrites()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        method, path = scope["method"], scope["path"]
        in_url = _token_parameter(scope.get("query_string", b""))
        if in_url is not None:
            await _error_response(
                BadRequest(
                    f"a token was sent in the URL (query parameter {in_url!r}), where access logs record it: "
                    "send it as the Authorization: Bearer header, and replace the token if it was a real one"
                )
            )(scope, receive, send)
            return
        headers = Headers(scope=scope)
        length = headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > self.settings.max_request_bytes:
            await _error_response(
                PayloadTooLarge(f"request body is {length} bytes; the limit is {self.settings.max_request_bytes}")
            )(scope, receive, send)
            return
        if length is None and method in _MUTATING and headers.get("transfer-encoding"):
            # Without a length the body could not be bounded before it is spooled.
            await JSONResponse(
                {
                    "error": "length_required",
                    "detail": "send a Content-Length header (chunked uploads are not accepted)",
                },
                status_code=411,
            )(scope, receive, send)
            return
        # The routes' own dependencies check tokens only after the body is parsed, files
        # spooled to disk: a request without the token is refused here, unread.
        presented = bearer_token(headers.get("authorization"))
        mutation = method in _MUTATING and path.startswith("/v1/buildings")
        # With a trailing slash too: the router redirects it to the route (307), and it must
        # not be taken for an admin mutation on the way (a 401 and an audit row).
        localize = path.rstrip("/").endswith("/localize") or _is_journey(path)
        if mutation and localize:
            if not client_admitted(self.settings, presented):
                await _error_response(Unauthorized(CLIENT_TOKEN_REQUIRED))(scope, receive, send)
                return
        # Admin mutations only: a localize request (or a journey's) is a question, not an action on the map.
        if not mutation or localize:
            await self.app(scope, receive, send)
            return

        if not token_matches(presented, self.settings.admin_token):
            # Counted in memory and logged, never written: a flood of these cost a row each.
            self.refused.note(method, path)
            await _error_response(Unauthorized(ADMIN_TOKEN_REQUIRED))(scope, receive, send)
            return
        # The row of a mutation carried out is written in its own transaction (app.deps.get_session);
        # one that failed is written here, once its answer has gone.
        pending = PendingAudit(method)
        scope.setdefault("state", {})[AUDIT_STATE] = pending
        answered: int | None = None

        async def audited_send(message: Message) -> None:
            nonlocal answered
            if message["type"] == "http.response.start":
                answered = message["status"]
            await send(message)
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                await _audit_failure(scope, pending, answered)

        try:
            await self.app(scope, receive, audited_send)
        except Exception:
            # The 500 is sent by Starlette's outermost middleware, past this one: audit it here.
            if answered is None:
                await _audit_failure(scope, pending, 500)
            raise


def _is_journey(path: str) -> bool:
    """A phone route of journeys (``/v1/buildings/{id}/journeys...``): questions, like localize."""
    parts = path.strip("/").split("/")
    return len(parts) >= 4 and parts[:2] == ["v1", "buildings"] and parts[3] == "journeys"


def _token_parameter(query_string: bytes) -> str | None:
    """The first query parameter named as a token carrier (any case), or None."""
    if not query_string:
        return None
    for name, _ in parse_qsl(query_string.decode("latin-1"), keep_blank_values=True):
        if name.lower() in TOKEN_PARAMETERS:
            return name
    return None


def _install_middleware(app: FastAPI, settings: Settings) -> None:
    app.add_middleware(BoundAndAudit, settings=settings)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"], allow_headers=["*"]
        )


async def _audit_failure(scope: Scope, pending: PendingAudit, status_code: int | None) -> None:
    """The row of an admin mutation whose own transaction did not write one (it failed), in
    a transaction of its own. Not for a storage failure (503, 507): that write would wait on
    the same database for nothing, so it is a log line."""
    if pending.written or status_code is None:
        return
    request = Request(scope)
    route = scope.get("route")
    path = getattr(route, "path", request.url.path)
    if status_code in (503, 507):
        log.warning("admin %s %s answered %d; not written to the audit log", pending.method, ascii(path), status_code)
        return
    await run_in_threadpool(_write_audit_row, request.app.state.session_factory, path, pending.method, status_code)


def _write_audit_row(session_factory, path: str, method: str, status_code: int) -> None:
    try:
        with session_scope(session_factory) as session:
            add_audit_row(session, path, method, "admin", status_code)
    except StorageUnavailable as exc:  # a full or read-only disk: one line, not a traceback per request
        log.warning("could not write the audit log: %s", exc.detail)
    except Exception:  # auditing must never turn a good answer into an error
        log.exception("could not write the audit log")


def create_app(settings: Settings | None = None) -> FastAPI:
    """The application for ``settings`` (read from the environment when omitted).

    The database must already be migrated (``app.db.migrate_to_head``).
    """
    settings = settings or Settings()
    app = FastAPI(
        title="Wayfinder",
        version="0.1.0",
        description="Visual indoor localization and step-count navigation for blind and visually impaired people.",
        lifespan=lifespan,
        docs_url=None,  # install_docs serves it without a CDN
        redoc_url=None,
    )
    app.state.settings = settings
    _install_error_handlers(app)
    _install_middleware(app, settings)
    for router in ROUTERS:
        app.include_router(router)
    install_docs(app)
    install_web(app)
    return app
