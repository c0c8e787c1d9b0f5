"""Walk-through uploads: a video or a frame sequence becomes key-frame images (a job)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Path, Response, UploadFile, status

from app.api.params import INVALID_REQUEST, MAX_ID, BuildingId
from app.api.uploads import read_bounded
from app.deps import AdminDep, JobRunnerDep, RegistryDep, SessionDep, SettingsDep
from app.errors import PayloadTooLarge
from app.models import Walk
from app.schemas.common import ErrorBody
from app.schemas.walks import ConfirmRequest, ConfirmResponse, WalkCreated, WalkList, WalkOut
from app.services import walk_confirm, walks

router = APIRouter(
    prefix="/v1/buildings/{building_id}/walks",
    tags=["walks"],
    responses={401: {"model": ErrorBody}, 404: {"model": ErrorBody}, **INVALID_REQUEST},
)

WalkId = Annotated[int, Path(ge=1, le=MAX_ID, description="the walk's id")]


def _out(walk: Walk) -> WalkOut:
    return WalkOut(
        id=walk.id,
        building_id=walk.building_id,
        name=walk.name,
        mode=walk.mode,
        source=walk.source,
        state=walk.state,
        tag=walk.tag,
        segments=walk.segments,
        job_id=walk.job_id,
        error=walk.error,
        proposal=walk.proposal,
        path=(walk.proposal or {}).get("path"),
        proposed_edges=(walk.proposal or {}).get("proposed_edges"),
        proposed_layout=(walk.proposal or {}).get("proposed_layout"),
        result=walk.result,
        created_at=walk.created_at,
        updated_at=walk.updated_at,
    )


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=WalkCreated,
    responses={409: {"model": ErrorBody}, 413: {"model": ErrorBody}},
)
def upload_walk(
    building_id: BuildingId,
    _: AdminDep,
    session: SessionDep,
    settings: SettingsDep,
    registry: RegistryDep,
    runner: JobRunnerDep,
    video: Annotated[UploadFile | None, File(description="an MP4, MOV, AVI or MKV walk-through video")] = None,
    files: Annotated[list[UploadFile] | None, File(description="or: the walk's frames in order (JPEG/PNG)")] = None,
    tag: Annotated[
        str | None,
        Form(
            min_length=1,
            max_length=200,
            description=("the place the walk shows (the default for frames outside segments)"),
        ),
    ] = None,
    segments: Annotated[
        str | None,
        Form(
            max_length=200_000,
            description=(
                'JSON [{"start_s", "end_s", "tag"}]: stretches at several places, in seconds from the first frame '
                "(for files: frame index / WAYFINDER_WALK_FRAMES_FPS)"
            ),
        ),
    ] = None,
    walk: Annotated[str | None, Form(max_length=200, description="the walk's name (default walk-<id>)")] = None,
    learn: Annotated[
        str | None,
        Form(
            max_length=16,
            description=(
                "'propose': localize an untagged walk and propose segments; nothing is stored until confirmed"
            ),
        ),
    ] = None,
    steps: Annotated[
        int | None,
        Form(description="learn=propose: the pedometer's step count for the whole walk (shares out the edges' steps)"),
    ] = None,
    step_length_m: Annotated[
        float | None,
        Form(description="learn=propose: metres a step (default 0.7), for the proposed layout"),
    ] = None,
    fov_degrees: Annotated[
        float | None,
        Form(description="learn=propose: the camera's field of view across the frame's long side (default 65)"),
    ] = None,
) -> WalkCreated:
    """Upload a walk-through (a video or its frames in order) and queue a job that turns it into
    key-frame images; poll `GET /v1/jobs/{job_id}` or `GET .../walks/{walk_id}`.

    Give `tag` (or `segments`) to store the key frames at those places, or `learn=propose` to
    have the server localize an untagged walk and propose segments, stored only once confirmed.
    413 over the size or frame-count limit; 409 while another walk of the building is processed,
    or for `learn=propose` before the building is trained.

    With `learn=propose` the answer also proposes the edges between the places the walk passes
    (`proposed_edges`: steps and the turn at each place) and coordinates for the places that
    have none (`proposed_layout`), from the video's own motion; `steps` (the pedometer's count
    for the whole walk) or `step_length_m` set their scale."""
    parsed = walks.parse_segments(segments)
    video_upload = None
    if video is not None:
        # A video is one long file: bounded by the request limit, not the per-image one.
        video_upload = walks.Upload(video.filename or "video", read_bounded(video, settings.max_request_bytes))
    frames = None
    if files:
        if len(files) > settings.walk_max_frames:
            raise PayloadTooLarge(f"{len(files)} frames in one walk; the limit is {settings.walk_max_frames}")
        frames = [
            walks.Upload(upload.filename or f"files[{i}]", read_bounded(upload, settings.max_upload_bytes))
            for i, upload in enumerate(files)
        ]
    request = walks.WalkRequest(
        mode="propose" if learn == "propose" else (learn or "map"),
        tag=tag,
        segments=parsed,
        name=walk,
        video=video_upload,
        files=frames,
        odometry=walks.OdometryOptions(steps, step_length_m, fov_degrees),
    )
    created = walks.create_walk(session, settings, registry, building_id, request, runner=runner)
    return WalkCreated(job_id=created.job_id, walk_id=created.id)


@router.get("", response_model=WalkList)
def list_walks(building_id: BuildingId, _: AdminDep, session: SessionDep) -> WalkList:
    """The building's walks, oldest first."""
    return WalkList(walks=[_out(w) for w in walks.list_walks(session, building_id)])


@router.get("/{walk_id}", response_model=WalkOut)
def get_walk(building_id: BuildingId, walk_id: WalkId, _: AdminDep, session: SessionDep) -> WalkOut:
    """One walk: its state, the proposal (with `learn=propose`) and the result once stored."""
    return _out(walks.get_walk(session, building_id, walk_id))


@router.get(
    "/{walk_id}/keyframes/{position}/content",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}, "image/png": {}}}},
)
def keyframe_content(
    building_id: BuildingId,
    walk_id: WalkId,
    position: Annotated[int, Path(ge=0, le=MAX_ID, description="the key frame's position")],
    _: AdminDep,
    session: SessionDep,
) -> Response:
    """A proposed key frame's bytes (JPEG or PNG); `proposal.segments[i].keyframes` lists the
    positions."""
    keyframe = walks.get_keyframe(session, building_id, walk_id, position)
    media = "image/png" if keyframe.content.startswith(b"\x89PNG") else "image/jpeg"
    return Response(content=keyframe.content, media_type=media)


@router.post("/{walk_id}/confirm", response_model=ConfirmResponse, responses={409: {"model": ErrorBody}})
def confirm_walk(
    building_id: BuildingId,
    walk_id: WalkId,
    body: ConfirmRequest,
    _: AdminDep,
    session: SessionDep,
    settings: SettingsDep,
) -> ConfirmResponse:
    """Decide each proposed segment: store its key frames at an existing `tag`, at a `new_place`
    (added to the graph), or `skip` it. `edges` and `layout` take `proposed_edges` and
    `proposed_layout` entries as they are or edited (a layout entry needs the place's `tag`).
    All decisions are stored together or none; 409 when the walk has no proposal waiting."""
    decisions = [
        walk_confirm.Decision(
            index=s.index,
            tag=s.tag,
            skip=s.skip,
            new_place=None
            if s.new_place is None
            else walk_confirm.NewPlaceSpec(
                s.new_place.tag,
                s.new_place.name,
                s.new_place.floor,
                tuple(walk_confirm.ConnectSpec(c.tag, c.steps, c.via) for c in s.new_place.connect_to),
            ),
        )
        for s in body.segments
    ]
    edges = [walk_confirm.EdgeDecision(e.from_, e.to, e.steps, e.via) for e in body.edges]
    layout = [walk_confirm.PlaceXY(p.tag, p.x, p.y) for p in body.layout]
    walk = walk_confirm.confirm_walk(session, settings, building_id, walk_id, decisions, edges, layout)
    return ConfirmResponse(walk_id=walk.id, state=walk.state, result=walk.result or {})


@router.delete("/{walk_id}", status_code=status.HTTP_204_NO_CONTENT, responses={409: {"model": ErrorBody}})
def delete_walk(building_id: BuildingId, walk_id: WalkId, _: AdminDep, session: SessionDep) -> Response:
    """Delete the walk and what it still holds (its upload, proposed key frames); images it
    already stored stay. 409 while its job is queued or running."""
    walks.delete_walk(session, building_id, walk_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
