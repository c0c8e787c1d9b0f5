from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.navigation.graph import MAX_COORDINATE

__all__ = [
    "SegmentIn",
    "WalkCreated",
    "WalkOut",
    "WalkList",
    "ConnectTo",
    "NewPlace",
    "ConfirmSegment",
    "ConfirmEdge",
    "LayoutPoint",
    "ConfirmRequest",
    "ConfirmResponse",
]


class SegmentIn(BaseModel):
    """A stretch of the walk shown at one place, in seconds from the first frame."""

    model_config = ConfigDict(extra="forbid")

    start_s: float = Field(ge=0.0, allow_inf_nan=False, description="where the stretch starts, in seconds")
    end_s: float = Field(gt=0.0, allow_inf_nan=False, description="where it ends, in seconds (after start_s)")
    tag: str = Field(min_length=1, max_length=200, description="the place the stretch shows")


class WalkCreated(BaseModel):
    job_id: int = Field(description="the job processing the walk: poll GET /v1/jobs/{job_id}")
    walk_id: int = Field(description="the walk: GET .../walks/{walk_id}")


class WalkOut(BaseModel):
    id: int = Field(description="the walk's id")
    building_id: int = Field(description="the building it maps")
    name: str = Field(description="the walk's name; its key frames are stored under it as their walk")
    mode: Literal["map", "propose"] = Field(
        description="map: store key frames at the given places; propose: localize and propose segments"
    )
    source: Literal["video", "files"] = Field(description="uploaded as a video or as frames")
    state: Literal["queued", "processing", "proposed", "stored", "failed"] = Field(
        description="proposed: waiting for POST .../confirm; stored: its key frames are images of the map"
    )
    tag: str | None = Field(description="the place given for the whole walk, if any")
    segments: list[dict[str, Any]] | None = Field(description="the segments given with the upload, if any")
    job_id: int | None = Field(description="the job that processes it")
    error: str | None = Field(description="why it failed; null unless state is failed")
    proposal: dict[str, Any] | None = Field(
        description="with learn=propose, once proposed: the segments found, each with the place it matched (if "
        "any), its confidence and the positions of its key frames"
    )
    path: dict[str, Any] | None = Field(
        default=None,
        description="learn=propose: the key frames' estimated positions and headings, and the segments along the path",
    )
    proposed_edges: list[dict[str, Any]] | None = Field(
        default=None, description="learn=propose: [{from, to, steps, turn, unsure, ...}] between consecutive places"
    )
    proposed_layout: list[dict[str, Any]] | None = Field(
        default=None, description="learn=propose: [{segment, tag, x, y}] for the places that have no coordinates"
    )
    result: dict[str, Any] | None = Field(
        description="once stored: the images stored and the duplicates skipped, in all and per place"
    )
    created_at: datetime = Field(description="when it was uploaded")
    updated_at: datetime = Field(description="when its state last changed")


class WalkList(BaseModel):
    walks: list[WalkOut] = Field(description="the building's walks, oldest first")


class ConnectTo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    tag: str = Field(min_length=1, max_length=200, description="an existing place to link the new one to")
    # Checked by the graph service, so the 422 names the edge (as PUT /graph does).
    steps: int = Field(description="walking steps between the two places")
    via: Literal["walk", "stairs", "elevator"] = Field(default="walk", description="how the link is travelled")


class NewPlace(BaseModel):
    model_config = ConfigDict(extra="forbid")

    tag: str = Field(min_length=1, max_length=200, description="the new place's tag, not yet in the graph")
    name: str = Field(min_length=1, max_length=200, description="the new place's name as spoken to the user")
    floor: int | None = Field(default=None, ge=-1000, le=1000, description="its floor number")
    connect_to: list[ConnectTo] = Field(
        default_factory=list, max_length=100, description="links to add from it to existing places (both ways)"
    )


class ConfirmSegment(BaseModel):
    """One proposed segment's fate: an existing ``tag``, a ``new_place``, or ``skip``."""

    model_config = ConfigDict(extra="forbid")

    index: int = Field(ge=0, le=100_000, description="the segment's position in proposal.segments")
    tag: str | None = Field(
        default=None, min_length=1, max_length=200, description="store its key frames at this existing place"
    )
    new_place: NewPlace | None = Field(default=None, description="add this place and store its key frames there")
    skip: bool = Field(default=False, description="true: store nothing of it")

    @model_validator(mode="after")
    def _one_choice(self) -> ConfirmSegment:
        chosen = sum([self.tag is not None, self.new_place is not None, self.skip])
        if chosen != 1:
            raise ValueError("give exactly one of 'tag', 'new_place' or 'skip': true")
        return self


class ConfirmEdge(BaseModel):
    """An edge to add (or, between two places already joined on foot, whose steps to set):
    a ``proposed_edges`` entry as proposed or edited. Tags are existing places or new
    places of this confirmation."""

    model_config = ConfigDict(extra="ignore", populate_by_name=True)

    from_: str = Field(alias="from", min_length=1, max_length=200, description="the tag of one end")
    to: str = Field(min_length=1, max_length=200, description="the tag of the other end")
    # Checked by the graph service, so the 422 names the edge (as PUT /graph does).
    steps: int = Field(description="steps between the two places")
    via: Literal["walk", "stairs", "elevator"] = Field("walk", description="how the edge is travelled")


class LayoutPoint(BaseModel):
    """A place's coordinates: x to the east, y to the north (``proposed_layout``, in metres)."""

    model_config = ConfigDict(extra="ignore")

    tag: str = Field(min_length=1, max_length=200, description="the place's tag")
    x: float = Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE, allow_inf_nan=False, description="metres to the east")
    y: float = Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE, allow_inf_nan=False, description="metres to the north")


class ConfirmRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "segments": [
                        {"index": 0, "tag": "floor3/lift"},
                        {
                            "index": 1,
                            "new_place": {
                                "tag": "floor3/quiet_room",
                                "name": "Floor 3 quiet room",
                                "floor": 3,
                                "connect_to": [{"tag": "floor3/lift", "steps": 12}],
                            },
                        },
                        {"index": 2, "skip": True},
                    ],
                    "edges": [{"from": "floor3/lift", "to": "floor3/quiet_room", "steps": 12}],
                    "layout": [{"tag": "floor3/quiet_room", "x": 8.4, "y": 0.0}],
                }
            ]
        },
    )

    segments: list[ConfirmSegment] = Field(
        min_length=1, max_length=10_000, description="a decision per proposed segment"
    )
    edges: list[ConfirmEdge] = Field(
        default_factory=list,
        max_length=10_000,
        description="edges to add or update: proposed_edges entries, edited or not",
    )
    layout: list[LayoutPoint] = Field(
        default_factory=list,
        max_length=10_000,
        description="coordinates to set: proposed_layout entries, edited or not",
    )


class ConfirmResponse(BaseModel):
    walk_id: int = Field(description="the walk")
    state: str = Field(description="stored, once its key frames are images of the map")
    result: dict[str, Any] = Field(
        description="what was stored: image ids, duplicates skipped, places created, per segment"
    )
