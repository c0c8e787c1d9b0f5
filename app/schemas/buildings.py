from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["BuildingCreate", "ConfidenceState", "IndexState", "BuildingOut", "BuildingList"]


class BuildingCreate(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"name": "IE Tower"}]})

    name: str = Field(min_length=1, max_length=200, description="the building's name, unique on this server")


class ConfidenceState(BaseModel):
    fitted: bool = Field(
        description="the confidence of a photo checked by the homography test comes from a model "
        "fitted on this map; false: from a built-in model (see note)"
    )
    answered: int | None = Field(default=None, description="self-calibration answers it was fitted on")
    right: int | None = Field(default=None, description="how many of them were right")
    note: str | None = Field(default=None, description="why no model was fitted, and what to do")


class IndexState(BaseModel):
    state: Literal["none", "ready", "unavailable"] = Field(
        description="none: never trained; ready: localize answers; unavailable: the stored index failed to load"
    )
    version: int | None = Field(default=None, description="the serving index's version, counting up per training")
    trained_at: datetime | None = Field(default=None, description="when the serving index was trained")
    vocabulary_size: int | None = Field(default=None, description="visual words in the index's vocabulary")
    n_images: int | None = Field(default=None, description="images in the serving index")
    reason: str | None = Field(
        default=None, description="why the index is unavailable, or a note on a ready one (e.g. not loaded yet)"
    )
    mode: Literal["full", "incremental"] | None = Field(default=None, description="how the serving index was made")
    retrain_advisable: bool | None = Field(
        default=None, description="a full training is advisable (see advice); null without an index"
    )
    advice: str | None = Field(default=None, description="a sentence on whether and why to train again")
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

    id: int = Field(description="the building's id")
    name: str = Field(description="the building's name")
    created_at: datetime = Field(description="when the building was created")
    image_count: int = Field(description="images stored")
    node_count: int = Field(description="places in its graph")
    index: IndexState = Field(description="the serving index, which localize answers from")


class BuildingList(BaseModel):
    buildings: list[BuildingOut] = Field(description="every building, by id")
