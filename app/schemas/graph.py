from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from app.navigation.graph import MAX_COORDINATE, MAX_EDGES, MAX_NODES

__all__ = ["NodeIn", "EdgeIn", "GraphIn", "GraphOut"]


Coordinate = Annotated[
    float | None,
    Field(
        allow_inf_nan=False,
        ge=-MAX_COORDINATE,
        le=MAX_COORDINATE,
        strict=True,
        description="position on the floor plan, any unit; stored, not used by routing",
    ),
]


# Strict: true, "12" or "yes" are mistakes to refuse, not to store as 1, 12 and true. A
# strict float still takes a JSON integer.
class NodeIn(BaseModel):
    tag: str = Field(
        min_length=1, max_length=200, description="the place's identifier, unique in the building (floor3/lift)"
    )
    name: str = Field(min_length=1, max_length=200, description="the place's name as spoken to the user")
    floor: int | None = Field(
        default=None, ge=-1000, le=1000, strict=True, description="floor number (negative below ground)"
    )
    x: Coordinate = None
    y: Coordinate = None


class EdgeIn(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    from_: str = Field(alias="from", max_length=200, description="the tag the link starts at")
    to: str = Field(max_length=200, description="the tag the link ends at")
    # Its range is checked by the service, so the 422 names the edge rather than a JSON path.
    steps: int = Field(strict=True, description="walking steps from one end to the other, 1 or more")
    via: Literal["walk", "stairs", "elevator"] = Field(default="walk", description="how the link is travelled")
    bidirectional: bool = Field(default=True, strict=True, description="false: only from `from` to `to`")


class GraphIn(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "nodes": [
                        {"tag": "floor3/lift", "name": "Floor 3 lift", "floor": 3},
                        {"tag": "floor3/cafe", "name": "Floor 3 cafe", "floor": 3},
                    ],
                    "edges": [
                        {"from": "floor3/lift", "to": "floor3/cafe", "steps": 24, "via": "walk", "bidirectional": True}
                    ],
                }
            ]
        }
    )

    nodes: list[NodeIn] = Field(max_length=MAX_NODES, description="the building's places")
    edges: list[EdgeIn] = Field(
        default_factory=list, max_length=MAX_EDGES, description="the links between places, with their steps"
    )


class GraphOut(GraphIn):
    pass
