"""Path parameters shared by the routers, and the error answer every router documents."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path

from app.schemas.common import ErrorBody

__all__ = ["MAX_ID", "BuildingId", "ImageId", "JobId", "INVALID_REQUEST"]

# Ids are INTEGER columns: 32-bit on PostgreSQL, 64-bit on SQLite. A larger number could never
# name a row, and handing it to the driver fails (OverflowError, NumericValueOutOfRange) as a 500,
# so it is refused with a 422 before any query.
MAX_ID = 2**31 - 1

BuildingId = Annotated[int, Path(ge=1, le=MAX_ID, description="the building's id")]
ImageId = Annotated[int, Path(ge=1, le=MAX_ID, description="the image's id")]
JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="the job's id")]

# Request validation errors are answered as ErrorBody (``{"error", "detail", "errors"}``, see
# app.main), not FastAPI's default ``HTTPValidationError``; documenting 422 on a router keeps
# FastAPI from advertising the default shape for its routes.
INVALID_REQUEST: dict[int | str, dict[str, Any]] = {422: {"model": ErrorBody}}
