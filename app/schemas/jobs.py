from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["TrainRequest", "JobCreated", "JobOut"]


class TrainRequest(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{}, {"vocabulary_size": 5000}]})

    vocabulary_size: int | None = Field(default=None, ge=2, le=200_000,
                                        description="words k; chosen from the descriptor count when absent")


class JobCreated(BaseModel):
    job_id: int


class JobOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 3, "state": "running", "progress": 0.42, "message": "k-means (10000 words)", "error": None,
        "building_id": 1, "kind": "train", "created_at": "2026-12-14T10:00:00Z",
        "started_at": "2026-12-14T10:00:01Z", "finished_at": None, "result": None,
    }]})

    id: int
    state: Literal["queued", "running", "succeeded", "failed"]
    progress: float
    message: str | None
    error: str | None
    building_id: int | None
    kind: str
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    result: dict[str, Any] | None
