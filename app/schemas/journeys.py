"""The phone app's journeys: ``POST .../journeys``, its observations, ``GET`` and ``DELETE``.

``services.journeys`` builds the answers as plain dicts; these models document them in
``/openapi.json``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.localization import PhotoReport, RouteOut

__all__ = ["JourneyCreate", "JourneyCandidate", "JourneyAnswer", "JourneyState"]


class JourneyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    destination: str | None = Field(None, min_length=1, max_length=200, description="a tag or place name to go to")
    start: str | None = Field(None, min_length=1, max_length=200, description="the tag or place name you start at")
    floor: int | None = Field(None, ge=-200, le=500, description="the floor you start on")


class JourneyCandidate(BaseModel):
    tag: str = Field(description="the place's tag")
    name: str = Field(description="the place's name, to speak")
    probability: float = Field(ge=0, le=1, description="the probability that you are there")


class JourneyAnswer(BaseModel):
    """Where you now are, and what to do next. ``status`` as in localize, from the
    journey's belief: every observation so far counts, not the last photo alone."""

    id: str = Field(description="the journey's id: an unguessable token, the only way to reach it")
    state: Literal["active", "arrived"] = Field(description="active until the destination is reached")
    status: Literal["localized", "uncertain", "not_found"] = Field(
        description="localized: tag is where you are; uncertain: take advice; not_found: you seem off the map"
    )
    tag: str | None = Field(description="the place you are believed at; null unless localized or uncertain")
    name: str | None = Field(description="that place's name, to speak")
    floor: int | None = Field(description="that place's floor, if the graph gives it")
    confidence: float = Field(ge=0, le=1, description="the probability that tag is right")
    candidates: list[JourneyCandidate] = Field(description="the likeliest places, likeliest first")
    unmapped: float = Field(ge=0, le=1, description="the probability that you are somewhere the map does not hold")
    evidence: dict[str, Any] = Field(description="what the motion, the photo and a confirmed place each contributed")
    photo: PhotoReport | None = Field(description="the current photo's quality, when one was sent")
    advice: str | None = Field(description="when you cannot be placed: a sentence for text-to-speech on what helps")
    route: RouteOut | None = Field(description="the route left from where you are, when you are placed")
    next_instruction: str | None = Field(description="one sentence: what to do next")
    off_route: bool = Field(description="you left the planned route")
    rerouted: bool = Field(description="the route was planned again from where you are")
    arrived: bool = Field(description="you are at the destination")
    destination: str | None = Field(description="the destination's tag, if one was given")
    observations: int = Field(description="observations taken so far")
    expires_at: str = Field(description="when the journey and all it kept are deleted (ISO 8601)")
    timings_ms: dict[str, float] = Field(default_factory=dict, description="where this answer's time went, per stage")


class JourneyState(BaseModel):
    id: str = Field(description="the journey's id")
    state: Literal["active", "arrived"] = Field(description="active until the destination is reached")
    destination: str | None = Field(description="the destination's tag, if one was given")
    observations: int = Field(description="observations taken so far")
    photos: int = Field(description="photos among them (none is kept)")
    steps: int = Field(description="steps reported in all")
    created_at: str = Field(description="when it started (ISO 8601)")
    expires_at: str = Field(description="when it and all it kept are deleted (ISO 8601)")
    last_answer: dict[str, Any] | None = Field(description="the last observation's answer, as it was given")
