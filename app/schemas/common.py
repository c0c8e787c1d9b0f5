from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["ErrorBody"]


class ErrorBody(BaseModel):
    """Every 4xx/5xx answer: a stable machine code and a sentence for people."""

    model_config = ConfigDict(
        extra="allow", json_schema_extra={"examples": [{"error": "not_found", "detail": "building 7 does not exist"}]}
    )

    error: str = Field(description="a stable machine code, e.g. not_found, invalid_request, unknown_destination")
    detail: str | None = Field(default=None, description="what went wrong, in a sentence for people")
