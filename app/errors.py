"""Domain errors raised by services and the vision library.

Every error the service means to report to a client is a ``WayfinderError``.
One handler in ``app.main`` turns them into ``{"error": <code>, "detail": <message>}``
with the HTTP status each class carries. Nothing below imports FastAPI, so the
vision library and the services can raise these freely.

    WayfinderError (500 only if raised bare; never done on purpose)
    ├── NotFound ............................ 404  unknown building, tag, image or job
    ├── Conflict ............................ 409  state forbids the action
    │   ├── NotTrained ...................... 409  localize before an index exists
    │   ├── IndexUnavailable ................ 409  the stored index failed to load
    │   └── TooFewImages .................... 409  training with too little data
    ├── InvalidInput ........................ 422  well-formed HTTP, unacceptable content
    │   ├── InvalidImage .................... 422  not an image, corrupt, or empty
    │   ├── InvalidGraph .................... 422  duplicate tags, unknown tags, bad steps
    │   └── UnknownPlace .................... 422  no, or several, places match a route's start
    │       └── UnknownDestination .......... 422  no, or several, places match a destination
    ├── BadRequest .......................... 400  a request refused as sent (a token in the URL)
    ├── PayloadTooLarge ..................... 413  bytes or pixels over the limits
    ├── Unauthorized ........................ 401  missing or wrong bearer token
    ├── Overloaded .......................... 503  localize queue full; carries Retry-After
    │   └── RateLimited ..................... 429  one client over its localize rate; Retry-After
    └── StorageUnavailable .................. 503  database locked, read-only or unreachable; Retry-After
        └── StorageFull ..................... 507  disk full
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "WayfinderError",
    "NotFound",
    "Conflict",
    "NotTrained",
    "IndexUnavailable",
    "TooFewImages",
    "InvalidInput",
    "InvalidImage",
    "InvalidGraph",
    "UnknownPlace",
    "UnknownDestination",
    "BadRequest",
    "PayloadTooLarge",
    "Unauthorized",
    "RateLimited",
    "Overloaded",
    "StorageUnavailable",
    "StorageFull",
]


class WayfinderError(Exception):
    """Base of every error that reaches a client with a message."""

    status_code: int = 500
    code: str = "internal_error"

    def __init__(self, detail: str, *, extra: dict[str, Any] | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.extra = extra or {}

    def to_body(self) -> dict[str, Any]:
        body: dict[str, Any] = {"error": self.code, "detail": self.detail}
        body.update(self.extra)
        return body


class NotFound(WayfinderError):
    status_code = 404
    code = "not_found"


class Conflict(WayfinderError):
    status_code = 409
    code = "conflict"


class NotTrained(Conflict):
    code = "not_trained"


class IndexUnavailable(Conflict):
    code = "index_unavailable"


class TooFewImages(Conflict):
    code = "too_few_images"


class InvalidInput(WayfinderError):
    status_code = 422
    code = "invalid_input"


class InvalidImage(InvalidInput):
    code = "invalid_image"


class InvalidGraph(InvalidInput):
    code = "invalid_graph"


class UnknownPlace(InvalidInput):
    code = "unknown_place"


class UnknownDestination(UnknownPlace):
    code = "unknown_destination"


class BadRequest(WayfinderError):
    status_code = 400
    code = "bad_request"


class PayloadTooLarge(WayfinderError):
    status_code = 413
    code = "payload_too_large"


class Unauthorized(WayfinderError):
    status_code = 401
    code = "unauthorized"


class Overloaded(WayfinderError):
    status_code = 503
    code = "overloaded"

    def __init__(self, detail: str, *, retry_after_s: int = 1) -> None:
        super().__init__(detail, extra={"retry_after_s": retry_after_s})
        self.retry_after_s = retry_after_s


class RateLimited(Overloaded):
    """A 429 rather than a 503: the service is fine, this one client asks too often."""

    status_code = 429
    code = "rate_limited"


class StorageUnavailable(WayfinderError):
    status_code = 503
    code = "storage_unavailable"
    #: The Retry-After of the 503: a writer holding the lock is done in well under a second.
    retry_after_s = 2


class StorageFull(StorageUnavailable):
    status_code = 507
    code = "storage_full"
