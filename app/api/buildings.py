"""Buildings, their graph, and training (the mapper's admin routes)."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from app.api.params import INVALID_REQUEST, BuildingId
from app.db import ON_COMMIT
from app.deps import AdminDep, JobRunnerDep, RegistryDep, SessionDep, SettingsDep
from app.errors import Conflict
from app.schemas.buildings import BuildingCreate, BuildingList, BuildingOut, IndexState
from app.schemas.common import ErrorBody
from app.schemas.graph import GraphIn, GraphOut
from app.schemas.jobs import JobCreated, TrainRequest
from app.services import buildings, graph, jobs, training

router = APIRouter(
    prefix="/v1/buildings",
    tags=["buildings"],
    responses={401: {"model": ErrorBody}, 404: {"model": ErrorBody}, **INVALID_REQUEST},
)


def _out(info: buildings.BuildingInfo) -> BuildingOut:
    return BuildingOut(
        id=info.building.id,
        name=info.building.name,
        created_at=info.building.created_at,
        image_count=info.image_count,
        node_count=info.node_count,
        index=IndexState(**info.index),
    )


@router.post("", status_code=status.HTTP_201_CREATED, response_model=BuildingOut, responses={409: {"model": ErrorBody}})
def create_building(body: BuildingCreate, _: AdminDep, session: SessionDep, registry: RegistryDep) -> BuildingOut:
    """Create an empty building. 409 when the name is taken."""
    building = buildings.create_building(session, body.name)
    return _out(buildings.describe(session, building, registry))


@router.get("", response_model=BuildingList)
def list_buildings(_: AdminDep, session: SessionDep, registry: RegistryDep) -> BuildingList:
    """Every building, with its image and place counts and the state of its serving index."""
    return BuildingList(
        buildings=[_out(buildings.describe(session, b, registry)) for b in buildings.list_buildings(session)]
    )


@router.get("/{building_id}", response_model=BuildingOut)
def get_building(building_id: BuildingId, _: AdminDep, session: SessionDep, registry: RegistryDep) -> BuildingOut:
    """One building: counts, the serving index, whether a full training is advisable, and why an
    index that failed to load is unavailable."""
    return _out(buildings.describe(session, buildings.get_building(session, building_id), registry))


@router.delete("/{building_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_building(building_id: BuildingId, _: AdminDep, session: SessionDep, registry: RegistryDep) -> Response:
    """Delete the building with its graph, images, walks and indexes."""
    buildings.delete_building(session, building_id)
    session.info.setdefault(ON_COMMIT, []).append(lambda: registry.drop(building_id))
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.put("/{building_id}/graph", response_model=GraphOut, responses={422: {"model": ErrorBody}})
def put_graph(building_id: BuildingId, body: GraphIn, _: AdminDep, session: SessionDep) -> GraphOut:
    """Replace the building's places and the links between them, and answer the stored graph.

    Duplicate tags, links to unknown tags or steps out of range get 422 naming the problem, and
    the graph before stays; so does removing a place that still has images."""
    buildings.get_building(session, building_id)
    # What was written, not read back: the read would run with the write lock held.
    return _graph_body(*graph.replace_graph(session, building_id, *graph.specs_of(body)))


@router.get("/{building_id}/graph", response_model=GraphOut)
def get_graph(building_id: BuildingId, _: AdminDep, session: SessionDep) -> GraphOut:
    """The building's places and links, as `PUT` takes them."""
    buildings.get_building(session, building_id)
    return _graph_out(session, building_id)


def _graph_out(session, building_id: int) -> GraphOut:
    return _graph_body(*graph.get_graph(session, building_id))


def _graph_body(nodes, edges) -> GraphOut:
    # From plain dicts, validated by pydantic's core: a PUT builds this with the write lock
    # held, and one model object per node and edge took a third of that time.
    return GraphOut.model_validate(
        {
            "nodes": [{"tag": n.tag, "name": n.name, "floor": n.floor, "x": n.x, "y": n.y} for n in nodes],
            "edges": [
                {"from": a, "to": b, "steps": e.steps, "via": e.via, "bidirectional": e.bidirectional}
                for e, a, b in edges
            ],
        }
    )


@router.post(
    "/{building_id}/train",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobCreated,
    responses={409: {"model": ErrorBody}},
)
def train(
    building_id: BuildingId,
    _: AdminDep,
    session: SessionDep,
    settings: SettingsDep,
    runner: JobRunnerDep,
    body: TrainRequest | None = None,
) -> JobCreated:
    """Queue a training job and answer its id; poll `GET /v1/jobs/{job_id}`.

    The index before keeps answering `localize` until the new one is ready. 409 when the
    building is already training (the answer names the job), has too few images, or, for
    `mode: "incremental"`, has no serving index to extend."""
    body = body or TrainRequest()
    buildings.get_building(session, building_id)
    running = jobs.active_job(session, building_id, training.TRAIN)
    if running is not None:
        raise Conflict(
            f"building {building_id} is already training (job {running.id}, {running.state})",
            extra={"job_id": running.id},
        )
    training.check_trainable(session, settings, building_id)
    if body.mode == "incremental":
        training.check_extendable(session, building_id)
    params = {"vocabulary_size": body.vocabulary_size, "mode": body.mode}
    job = jobs.create_job(session, training.TRAIN, building_id, params, runner=runner)
    return JobCreated(job_id=job.id)
