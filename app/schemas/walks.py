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

    start_s: float = Field(ge=0.0, allow_inf_nan=False)
    end_s: float = Field(gt=0.0, allow_inf_nan=False)
    tag: str = Field(min_length=1, max_length=200)


class WalkCreated(BaseModel):
    job_id: int
    walk_id: int


class WalkOut(BaseModel):
    id: int
    building_id: int
    name: str
    mode: Literal["map", "propose"]
    source: Literal["video", "files"]
    state: Literal["queued", "processing", "proposed", "stored", "failed"]
    tag: str | None
    segments: list[dict[str, Any]] | None
    job_id: int | None
    error: str | None
    proposal: dict[str, Any] | None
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
    result: dict[str, Any] | None
    created_at: datetime
    updated_at: datetime


class WalkList(BaseModel):
    walks: list[WalkOut]


class ConnectTo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    tag: str = Field(min_length=1, max_length=200)
    # Checked by the graph service, so the 422 names the edge (as PUT /graph does).
    steps: int
    via: Literal["walk", "stairs", "elevator"] = "walk"


class NewPlace(BaseModel):
    model_config = ConfigDict(extra="forbid")

    tag: str = Field(min_length=1, max_length=200)
    name: str = Field(min_length=1, max_length=200)
    floor: int | None = Field(default=None, ge=-1000, le=1000)
    connect_to: list[ConnectTo] = Field(default_factory=list, max_length=100)


class ConfirmSegment(BaseModel):
    """One proposed segment's fate: an existing ``tag``, a ``new_place``, or ``skip``."""

    model_config = ConfigDict(extra="forbid")

    index: int = Field(ge=0, le=100_000)
    tag: str | None = Field(default=None, min_length=1, max_length=200)
    new_place: NewPlace | None = None
    skip: bool = False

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

    from_: str = Field(alias="from", min_length=1, max_length=200)
    to: str = Field(min_length=1, max_length=200)
    # Checked by the graph service, so the 422 names the edge (as PUT /graph does).
    steps: int
    via: Literal["walk", "stairs", "elevator"] = "walk"


class LayoutPoint(BaseModel):
    """A place's coordinates: x to the east, y to the north (``proposed_layout``, in metres)."""

    model_config = ConfigDict(extra="ignore")

    tag: str = Field(min_length=1, max_length=200)
    x: float = Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE, allow_inf_nan=False)
    y: float = Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE, allow_inf_nan=False)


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

    segments: list[ConfirmSegment] = Field(min_length=1, max_length=10_000)
    edges: list[ConfirmEdge] = Field(default_factory=list, max_length=10_000)
    layout: list[LayoutPoint] = Field(default_factory=list, max_length=10_000)


class ConfirmResponse(BaseModel):
    walk_id: int
    state: str
    result: dict[str, Any]
