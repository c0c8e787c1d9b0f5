"""Image upload (features extracted here, at ingest), listing, content and deletion."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Response, UploadFile, status

from app.api.params import INVALID_REQUEST, BuildingId, ImageId
from app.api.uploads import read_bounded
from app.deps import AdminDep, RegistryDep, SessionDep, SettingsDep
from app.errors import InvalidInput, PayloadTooLarge
from app.models import MAX_WALK_ORDER
from app.schemas.common import ErrorBody
from app.schemas.images import ImageList, ImageOut, UploadedImage, UploadResponse
from app.services import images

router = APIRouter(
    prefix="/v1/buildings/{building_id}/images",
    tags=["images"],
    responses={401: {"model": ErrorBody}, 404: {"model": ErrorBody}, **INVALID_REQUEST},
)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=UploadResponse,
    responses={
        409: {
            "model": ErrorBody,
            "description": "another upload stored the same bytes at the "
            "same moment; retry (the retry answers duplicate: true)",
        },
        413: {"model": ErrorBody},
        422: {"model": ErrorBody},
    },
)
def upload_images(
    building_id: BuildingId,
    _: AdminDep,
    session: SessionDep,
    settings: SettingsDep,
    files: Annotated[list[UploadFile], File(description="one or more JPEG or PNG files")],
    tag: Annotated[str, Form(min_length=1, max_length=200, description="the node the photos were taken at")],
    walk: Annotated[str | None, Form(max_length=200, description="the walk (sequence) the photos belong to")] = None,
    order: Annotated[
        int | None, Form(ge=0, le=MAX_WALK_ORDER, description="position of the first file in the walk")
    ] = None,
) -> UploadResponse:
    """Upload photos taken at the place `tag`; SIFT features are extracted now.

    All files are stored or none: a file that is not a JPEG or PNG gets 422, one over the size
    or file-count limit 413, a tag not in the graph 404. A file whose bytes are already stored is not
    stored again and comes back with `duplicate: true`. Train the building again to localize
    against the new photos."""
    if not files:
        raise InvalidInput("no files were uploaded; send one or more 'files' parts")
    if len(files) > settings.max_files_per_request:
        raise PayloadTooLarge(f"{len(files)} files in one request; the limit is {settings.max_files_per_request}")
    if order is not None and order + len(files) - 1 > MAX_WALK_ORDER:
        # File i is stored at order + i: the last one must stay within the bound too (an
        # export, which checks it, would fail for the building).
        raise InvalidInput(
            f"order {order} puts the last of {len(files)} files at {order + len(files) - 1}; "
            f"the largest order is {MAX_WALK_ORDER}"
        )
    items = [
        images.IngestItem(
            filename=upload.filename or f"files[{i}]",
            data=read_bounded(upload, settings.max_upload_bytes),
            tag=tag,
            walk=walk,
            order=None if order is None else order + i,
        )
        for i, upload in enumerate(files)
    ]
    results = images.ingest(session, settings, building_id, items)
    return UploadResponse(
        images=[
            UploadedImage(
                id=r.image.id,
                tag=r.tag,
                keypoints=r.keypoints,
                walk=r.image.walk,
                order=r.image.order,
                duplicate=r.duplicate,
            )
            for r in results
        ]
    )


@router.get("", response_model=ImageList)
def list_images(building_id: BuildingId, _: AdminDep, session: SessionDep, tag: str | None = None) -> ImageList:
    """The building's images (only those of place `tag` when given), without their bytes."""
    return ImageList(
        images=[
            ImageOut(
                id=image.id,
                tag=node_tag,
                walk=image.walk,
                order=image.order,
                content_type=image.content_type,
                width=image.width,
                height=image.height,
                byte_size=image.byte_size,
                sha256=image.sha256,
                keypoints=keypoints,
                created_at=image.created_at,
            )
            for image, node_tag, keypoints in images.list_images(session, building_id, tag)
        ]
    )


@router.get(
    "/{image_id}/content", response_class=Response, responses={200: {"content": {"image/jpeg": {}, "image/png": {}}}}
)
def image_content(building_id: BuildingId, image_id: ImageId, _: AdminDep, session: SessionDep) -> Response:
    """The image's bytes as uploaded (JPEG or PNG)."""
    image = images.get_image(session, building_id, image_id)
    return Response(content=image.content, media_type=image.content_type)


@router.delete("/{image_id}", status_code=status.HTTP_204_NO_CONTENT, responses={409: {"model": ErrorBody}})
def delete_image(
    building_id: BuildingId, image_id: ImageId, _: AdminDep, session: SessionDep, registry: RegistryDep
) -> Response:
    """Delete the image. 409 while the building is training."""
    images.delete_image(session, registry, building_id, image_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
