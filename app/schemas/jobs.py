from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["TrainRequest", "JobCreated", "JobOut"]


class TrainRequest(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{}, {"vocabulary_size": 5000}, {"mode": "incremental"}]})

    vocabulary_size: int | None = Field(
        default=None, ge=2, le=200_000, description="words k; chosen from the descriptor count when absent"
    )
    mode: Literal["full", "incremental"] = Field(
        default="full",
        description="full: train a new vocabulary; incremental: add the images stored since and drop the deleted "
        "ones on the serving index's vocabulary (seconds, no k-means)",
    )

    @model_validator(mode="after")
    def _size_is_for_full_training(self) -> TrainRequest:
        if self.mode == "incremental" and self.vocabulary_size is not None:
            raise ValueError("vocabulary_size applies to a full training; an incremental one keeps the vocabulary")
        return self


class JobCreated(BaseModel):
    job_id: int = Field(description="poll GET /v1/jobs/{job_id} for its progress")


class JobOut(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": 3,
                    "state": "running",
                    "progress": 0.42,
                    "message": "k-means (10000 words)",
                    "error": None,
                    "building_id": 1,
                    "kind": "train",
                    "created_at": "2026-12-14T10:00:00Z",
                    "started_at": "2026-12-14T10:00:01Z",
                    "finished_at": None,
                    "result": None,
                }
            ]
        }
    )

    id: int = Field(description="the job's id")
    state: Literal["queued", "running", "succeeded", "failed"] = Field(description="where the job is")
    progress: float = Field(description="share done, 0..1")
    message: str | None = Field(description="what it is doing now")
    error: str | None = Field(description="why it failed; null unless state is failed")
    building_id: int | None = Field(description="the building it works on")
    kind: str = Field(description="train or walk")
    created_at: datetime = Field(description="when it was queued")
    started_at: datetime | None = Field(description="when it started running")
    finished_at: datetime | None = Field(description="when it succeeded or failed")
    result: dict[str, Any] | None = Field(
        description="what it made, once succeeded: for a training the new index and its sizes, for a walk what "
        "it stored or proposed"
    )
