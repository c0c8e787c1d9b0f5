"""The phone app's journeys: follow one user from observation to observation."""

from __future__ import annotations

from contextlib import nullcontext
from typing import Annotated, Any

from fastapi import APIRouter, Form, Path, Response
from fastapi.responses import JSONResponse

from app.api.params import INVALID_REQUEST, BuildingId
from app.api.uploads import PhotoPart, PhotosPart, photo_uploads, read_bounded
from app.deps import ClientDep, GateDep, GraphsDep, LocalizeBudgetDep, RegistryDep, SessionDep, SettingsDep
from app.schemas.common import ErrorBody
from app.schemas.journeys import JourneyAnswer, JourneyCreate, JourneyState
from app.services import journeys, localization

router = APIRouter(
    prefix="/v1/buildings/{building_id}/journeys",
    tags=["journeys"],
    responses={401: {"model": ErrorBody}, 404: {"model": ErrorBody}, **INVALID_REQUEST},
)

JourneyId = Annotated[str, Path(min_length=1, max_length=64, description="the journey's id")]


@router.post("", status_code=201, responses={201: {"model": JourneyAnswer}, 409: {"model": ErrorBody}})
def create(
    building_id: BuildingId,
    _: ClientDep,
    session: SessionDep,
    settings: SettingsDep,
    graphs: GraphsDep,
    body: JourneyCreate | None = None,
) -> JSONResponse:
    """Start a journey: where you go (``destination``) and, if you know, where you start."""
    body = body or JourneyCreate(destination=None, start=None, floor=None)
    answer = journeys.create_journey(session, settings, graphs, building_id, body.destination, body.start, body.floor)
    return JSONResponse(answer, status_code=201)


@router.post(
    "/{journey_id}/observations",
    responses={
        200: {"model": JourneyAnswer},
        409: {"model": ErrorBody},
        413: {"model": ErrorBody},
        429: {"model": ErrorBody},
        503: {"model": ErrorBody},
    },
)
def observe(
    building_id: BuildingId,
    journey_id: JourneyId,
    _: ClientDep,
    localize_budget: LocalizeBudgetDep,
    gate: GateDep,
    session: SessionDep,
    settings: SettingsDep,
    registry: RegistryDep,
    graphs: GraphsDep,
    images: PhotosPart = None,
    image: PhotoPart = None,
    steps: Annotated[int | None, Form(ge=0, le=100_000, description="steps walked since the last observation")] = None,
    heading: Annotated[
        float | None, Form(ge=-360, le=360, allow_inf_nan=False, description="compass heading, degrees")
    ] = None,
    floor_change: Annotated[
        int | None, Form(ge=-200, le=200, description="floors gone up (negative: down), e.g. in an elevator")
    ] = None,
    floor: Annotated[int | None, Form(ge=-200, le=500, description="the floor you are on")] = None,
    at: Annotated[str | None, Form(min_length=1, max_length=200, description="the tag or place you are at")] = None,
) -> JSONResponse:
    """What happened since the last observation (any of these, at least one); answers where you now are.

    An observation with a photo runs a localize: it counts against the client's localize rate
    (429 with `Retry-After`) and takes a slot of its compute queue (503). One without takes neither."""
    if images or image is not None:
        localize_budget()
    uploads = photo_uploads(images, image, settings.max_upload_bytes, _no_photo_or_a_localize_s)
    # Only photos compute: motion alone needs no slot of the localize gate.
    with gate.admit() if uploads else nullcontext(None) as threads:
        files = tuple(
            (u.filename or f"images[{i}]", read_bounded(u, settings.max_upload_bytes)) for i, u in enumerate(uploads)
        )
        observation = journeys.Observation(files, steps, heading, floor_change, floor, at)
        answer = journeys.observe_journey(
            session, settings, registry, graphs, building_id, journey_id, observation, threads
        )
    return JSONResponse(answer)


@router.get("/{journey_id}", response_model=JourneyState)
def get(building_id: BuildingId, journey_id: JourneyId, _: ClientDep, session: SessionDep) -> dict[str, Any]:
    """The journey's state and its last answer."""
    return journeys.journey_state(session, building_id, journey_id)


@router.delete("/{journey_id}", status_code=204)
def delete(building_id: BuildingId, journey_id: JourneyId, _: ClientDep, session: SessionDep) -> Response:
    """End the journey: it and all it kept are deleted."""
    journeys.delete_journey(session, building_id, journey_id)
    return Response(status_code=204)


def _no_photo_or_a_localize_s(n_images: int) -> None:
    """An observation may come without a photo; one with photos takes what localize takes."""
    if n_images:
        localization.check_view_count(n_images)
