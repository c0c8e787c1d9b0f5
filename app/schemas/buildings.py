from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["BuildingCreate", "ConfidenceState", "IndexState", "BuildingOut", "BuildingList"]


class BuildingCreate(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"name": "IE Tower"}]})

    name: str = Field(min_length=1, max_length=200)


class ConfidenceState(BaseModel):
    fitted: bool = Field(
        description="the confidence of a photo checked by the homography test comes from a model "
        "fitted on this map; false: from a built-in model (see note)"
    )
    answered: int | None = Field(default=None, description="self-calibration answers it was fitted on")
    right: int | None = Field(default=None, description="how many of them were right")
    note: str | None = Field(default=None, description="why no model was fitted, and what to do")


class IndexState(BaseModel):
    state: Literal["none", "ready", "unavailable"]
    version: int | None = None
    trained_at: datetime | None = None
    vocabulary_size: int | None = None
    n_images: int | None = None
    reason: str | None = None
    mode: Literal["full", "incremental"] | None = Field(default=None, description="how the serving index was made")
    retrain_advisable: bool | None = Field(
        default=None, description="a full training is advisable (see advice); null without an index"
    )
    advice: str | None = None
    advice_numbers: dict[str, Any] | None = Field(
        default=None,
        description="what the advice rests on: images added/removed since the last full training, "
        "their share, mean quantization distances and their ratio",
    )
    confidence: ConfidenceState | None = Field(default=None, description="null without a loaded index")


class BuildingOut(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": 1,
                    "name": "IE Tower",
                    "created_at": "2026-12-14T10:00:00Z",
                    "image_count": 1528,
                    "node_count": 59,
                    "index": {
                        "state": "ready",
                        "version": 1,
                        "trained_at": "2026-12-14T10:30:00Z",
                        "vocabulary_size": 10000,
                        "n_images": 1528,
                        "reason": None,
                    },
                }
            ]
        }
    )

    id: int
    name: str
    created_at: datetime
    image_count: int
    node_count: int
    index: IndexState


class BuildingList(BaseModel):
    buildings: list[BuildingOut]
