"""The phone app's routes: localize a photo (or a few), and route between places."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Form, Query
from fastapi.responses import JSONResponse

from app.api.params import INVALID_REQUEST, BuildingId
from app.api.uploads import PhotoPart, PhotosPart, photo_uploads, read_bounded
from app.deps import ClientDep, GateDep, GraphsDep, LocalizeRateDep, RegistryDep, SessionDep, SettingsDep
from app.schemas.common import ErrorBody
from app.schemas.localization import LocalizeAnswer, RouteOut
from app.services import localization

router = APIRouter(
    prefix="/v1/buildings/{building_id}",
    tags=["localization"],
    responses={401: {"model": ErrorBody}, 404: {"model": ErrorBody}, **INVALID_REQUEST},
)


@router.post(
    "/localize",
    responses={
        200: {"model": LocalizeAnswer},
        409: {"model": ErrorBody},
        413: {"model": ErrorBody},
        422: {"model": ErrorBody},
        429: {"model": ErrorBody},
        503: {"model": ErrorBody},
    },
)
def localize(
    building_id: BuildingId,
    _: ClientDep,
    __: LocalizeRateDep,
    gate: GateDep,
    session: SessionDep,
    settings: SettingsDep,
    registry: RegistryDep,
    graphs: GraphsDep,
    images: PhotosPart = None,
    image: PhotoPart = None,
    destination: Annotated[
        str | None, Form(max_length=200, description="a tag or place name to route to (see above for the matching)")
    ] = None,
    tests: Annotated[
        str | None,
        Form(max_length=200, description="comma-separated subset of homography,query_expansion,graph,sequence"),
    ] = None,
    scorer: Annotated[str, Form(max_length=20, description="tfidf (default) or fabmap")] = "tfidf",
    floor: Annotated[int | None, Form(ge=-200, le=500, description="the floor you are on, if you know it")] = None,
    near: Annotated[
        str | None, Form(min_length=1, max_length=200, description="a tag or place name you were at a moment ago")
    ] = None,
) -> JSONResponse:
    """Where am I? Send 1 to 5 photos; the answer names the place and how sure it is.

    `status` is `localized`, `uncertain` (take another photo) or `not_found`. With a
    `destination` and a localized photo, the answer carries the route there. A destination is
    a tag or a place name, matched ignoring case and accents: the exact tag, then an exact
    name, a tag or name that starts with it, the starts of a name's words ("post off"), and
    last words misspelt by one letter (4 to 7 letters) or two (8 or more; numbers must be
    right). A destination that matches several places or none gets 422 `unknown_destination`
    listing `candidates`. 409 before the building is trained, 413 for a file over the size
    limit, 429 or 503 with `Retry-After` when the server is busy: retry after that many seconds.

    Hints, when you know them: `floor`, the floor you are on, and `near`, a place you were at
    a moment ago (matched as `destination`). The answer is then one of the places they allow
    (that floor's, those a short walk from `near`), and a place elsewhere that looks alike no
    longer makes it uncertain. When the photo looks like a place the hints rule out, the
    answer is not `localized` unless an allowed place matched about as well, and `advice`
    says so. `hints` reports them and what the photo alone said. An unknown floor or place
    gets 422 naming the field."""
    uploads = photo_uploads(images, image, settings.max_upload_bytes, localization.check_view_count)
    with gate.admit() as threads:
        # Read only once admitted: until then the parts stay in Starlette's spooled
        # temporary files (on disk past 1 MB), so a request the gate sheds, or one waiting
        # in its queue, holds none of its up to 5 x 25 MB in memory.
        files = [
            (u.filename or f"images[{i}]", read_bounded(u, settings.max_upload_bytes)) for i, u in enumerate(uploads)
        ]
        body = localization.localize(
            session,
            settings,
            registry,
            building_id,
            files,
            destination,
            tests,
            scorer,
            threads,
            graphs=graphs,
            floor=floor,
            near=near,
        )
    # Rendered here, on the request's worker thread: the body is plain JSON types already, and
    # FastAPI's validation and encoding of a dict cost a hop to the thread pool and 0.3 ms of
    # the event loop per request.
    return JSONResponse(body)


@router.get("/route", response_model=RouteOut, responses={422: {"model": ErrorBody}})
def route(
    building_id: BuildingId,
    _: ClientDep,
    session: SessionDep,
    graphs: GraphsDep,
    source: Annotated[
        str, Query(alias="from", min_length=1, max_length=200, description="where you are: a tag or place name")
    ],
    target: Annotated[str, Query(alias="to", min_length=1, max_length=200, description="a tag or place name")],
) -> dict[str, Any]:
    """The shortest route by steps between two places, with sentences ready for text-to-speech.

    `from` and `to` each take a tag or a place name, matched as `destination` is in `localize`.
    A name that matches several places or none gets 422 listing `candidates` (`unknown_place`
    for `from`, `unknown_destination` for `to`). Two places with no route between them get 422."""
    return localization.route(session, building_id, source, target, graphs)
