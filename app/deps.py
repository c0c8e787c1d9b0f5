"""Request dependencies, as ``Annotated`` aliases. Everything comes from ``app.state``,
which the lifespan in ``app.main`` fills; nothing is created at import time.

The ones that only read ``app.state`` (or compare a token) are ``async``: FastAPI runs a
plain ``def`` dependency on the thread pool, and each such hop cost a localize request
time for nothing. The session stays a plain generator, because committing may wait on
the database."""

from __future__ import annotations

import hmac
from collections.abc import Callable, Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from app.api.admission import AdmissionGate, RateLimiter
from app.api.audit import AUDIT_STATE, PendingAudit, add_audit_row
from app.config import Settings
from app.db import session_scope
from app.errors import Unauthorized
from app.services.jobs import JobRunner
from app.services.localization import GraphCache
from app.services.serving import IndexRegistry

__all__ = [
    "SessionDep",
    "SettingsDep",
    "RegistryDep",
    "GraphsDep",
    "JobRunnerDep",
    "AdminDep",
    "ClientDep",
    "GateDep",
    "LocalizeRateDep",
    "LocalizeBudgetDep",
    "get_session",
    "token_matches",
]


def get_session(request: Request) -> Iterator[Session]:
    """The request's unit of work: commit if the route returns, roll back if it raises.
    This is the only place a request commits (through ``session_scope``). An admin
    mutation's audit row goes into this same transaction (``app.api.audit``)."""
    pending: PendingAudit | None = getattr(request.state, AUDIT_STATE, None)
    with session_scope(request.app.state.session_factory) as session:
        yield session
        if pending is not None:
            route = request.scope.get("route")
            status = getattr(route, "status_code", None) or 200
            add_audit_row(session, getattr(route, "path", request.url.path), pending.method, "admin", status)
    if pending is not None:
        pending.written = True


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_registry(request: Request) -> IndexRegistry:
    return request.app.state.registry


async def get_graphs(request: Request) -> GraphCache:
    return request.app.state.graphs


async def get_job_runner(request: Request) -> JobRunner | None:
    """The in-process runner, or None when this server leaves jobs to ``wayfinder worker``."""
    return request.app.state.job_runner


async def get_gate(request: Request) -> AdmissionGate:
    return request.app.state.admission


async def check_localize_rate(request: Request) -> None:
    """The optional per-client rate limit (``WAYFINDER_LOCALIZE_RATE_PER_MINUTE``)."""
    (await get_localize_budget(request))()


async def get_localize_budget(request: Request) -> Callable[[], None]:
    """A call that takes one localize of the client's rate (``check_localize_rate``), for a
    route that runs a localize only sometimes: a journey's observation with a photo."""
    limiter: RateLimiter | None = request.app.state.rate_limiter
    key = request.client.host if request.client else "unknown"

    def take() -> None:
        if limiter is not None:
            limiter.check(key)

    return take


ADMIN_TOKEN_REQUIRED = "a valid admin bearer token is required (Authorization: Bearer $WAYFINDER_ADMIN_TOKEN)"
CLIENT_TOKEN_REQUIRED = "a valid client bearer token is required (Authorization: Bearer $WAYFINDER_CLIENT_TOKEN)"


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization`` header's value, or None: the one reading of it, for
    the middleware and the routes' dependencies alike. RFC 7235 and 6750: the scheme
    ``Bearer`` in any case, one or more spaces, then the token, which holds no whitespace."""
    scheme, _, rest = (authorization or "").partition(" ")
    token = rest.strip(" ")
    if scheme.lower() != "bearer" or not token or any(c.isspace() for c in token):
        return None
    return token


def client_admitted(settings: Settings, presented: str | None) -> bool:
    """Whether a phone route (localize, route) admits a request presenting this token."""
    return not settings.client_token or token_matches(presented, settings.client_token)


def token_matches(presented: str | None, expected: str | None) -> bool:
    """Constant-time comparison; an unset expected token matches nothing."""
    if not presented or not expected:
        return False
    return hmac.compare_digest(presented.encode(), expected.encode())


class _Bearer(HTTPBearer):
    """``HTTPBearer`` (for the OpenAPI document) reading the header with ``bearer_token``, as
    the middleware does: one header cannot pass one check and fail the other."""

    async def __call__(self, request: HTTPConnection) -> HTTPAuthorizationCredentials | None:
        token = bearer_token(request.headers.get("authorization"))
        return None if token is None else HTTPAuthorizationCredentials(scheme="Bearer", credentials=token)


_bearer = _Bearer(
    auto_error=False,
    scheme_name="HTTPBearer",  # the OpenAPI security scheme's name, which generated clients use
    description="WAYFINDER_ADMIN_TOKEN (admin routes) or WAYFINDER_CLIENT_TOKEN",
)

Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


async def require_admin(request: Request, credentials: Credentials) -> None:
    presented = credentials.credentials if credentials is not None else None
    if not token_matches(presented, request.app.state.settings.admin_token):
        raise Unauthorized(ADMIN_TOKEN_REQUIRED)
    request.state.actor = "admin"


async def require_client(request: Request, credentials: Credentials) -> None:
    # Unset, or set empty (``WAYFINDER_CLIENT_TOKEN=``): the phone routes are open.
    if not client_admitted(request.app.state.settings, credentials.credentials if credentials is not None else None):
        raise Unauthorized(CLIENT_TOKEN_REQUIRED)


SessionDep = Annotated[Session, Depends(get_session, scope="function")]
SettingsDep = Annotated[Settings, Depends(get_settings)]
RegistryDep = Annotated[IndexRegistry, Depends(get_registry)]
GraphsDep = Annotated[GraphCache, Depends(get_graphs)]
JobRunnerDep = Annotated[JobRunner | None, Depends(get_job_runner)]
AdminDep = Annotated[None, Depends(require_admin)]
ClientDep = Annotated[None, Depends(require_client)]
GateDep = Annotated[AdmissionGate, Depends(get_gate)]
LocalizeRateDep = Annotated[None, Depends(check_localize_rate)]
LocalizeBudgetDep = Annotated[Callable[[], None], Depends(get_localize_budget)]
