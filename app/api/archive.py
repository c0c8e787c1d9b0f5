"""Export a building as one zip archive, and import such an archive as a new building."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Response, UploadFile, status

from app.api.params import INVALID_REQUEST, BuildingId
from app.api.uploads import read_bounded
from app.deps import AdminDep, RegistryDep, SessionDep, SettingsDep
from app.schemas.archive import ImportedBuilding
from app.schemas.common import ErrorBody
from app.services import archive

router = APIRouter(
    prefix="/v1/buildings",
    tags=["archive"],
    responses={401: {"model": ErrorBody}, 404: {"model": ErrorBody}, **INVALID_REQUEST},
)


@router.get(
    "/{building_id}/export",
    response_class=Response,
    responses={
        200: {
            "content": {"application/zip": {}},
            "description": "the building, graph, images, features and serving index",
        }
    },
)
def export_building(building_id: BuildingId, _: AdminDep, session: SessionDep) -> Response:
    """Download the building as one zip: its graph, images, features and serving index.

    Load it on another instance with `POST /v1/buildings/import`. 404 for an unknown building."""
    exported = archive.export_building(session, building_id)
    return Response(
        content=exported.data,
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{exported.filename}"'},
    )


@router.post(
    "/import",
    status_code=status.HTTP_201_CREATED,
    response_model=ImportedBuilding,
    responses={409: {"model": ErrorBody}, 413: {"model": ErrorBody}, 422: {"model": ErrorBody}},
)
def import_building(
    _: AdminDep,
    session: SessionDep,
    settings: SettingsDep,
    registry: RegistryDep,
    archive_file: Annotated[UploadFile, File(alias="archive", description="a zip from GET .../export")],
    name: Annotated[
        str | None,
        Form(
            min_length=1,
            max_length=200,
            description="name of the new building (default: the archive's); a name already taken gets 409",
        ),
    ] = None,
) -> ImportedBuilding:
    """Create a new building from a zip made by `GET /v1/buildings/{building_id}/export`.

    All or nothing: a damaged or foreign archive gets 422, one over the size limit 413, a name
    already taken 409, and none of them stores anything. The imported index answers `localize`
    as soon as this returns."""
    data = read_bounded(archive_file, settings.max_request_bytes)
    outcome = archive.import_building(session, settings, registry, data, name)
    return ImportedBuilding(
        id=outcome.building_id,
        name=outcome.name,
        image_count=outcome.image_count,
        node_count=outcome.node_count,
        index_version=outcome.index_version,
        vocabulary_size=outcome.vocabulary_size,
        source_name=outcome.source_name,
    )
