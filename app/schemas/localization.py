"""The phone app's answers: ``POST .../localize`` and ``GET .../route``.

``services.localization`` builds these bodies as plain dicts. The localize route renders
its body without validating it (that cost a thread-pool hop a request), so for it these
models are the documentation in ``/openapi.json``; the fuzz test
(``tests/api/test_fuzz.py``) checks the real answers against that document.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["RouteLeg", "RouteOut", "PlaceCandidate", "ImageMatch", "AnswerEvidence", "PhotoReport", "LocalizeAnswer"]


class RouteLeg(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    from_: str = Field(alias="from")
    to: str
    steps: int
    via: str = Field(description="walk, stairs or elevator")


class RouteOut(BaseModel):
    """The shortest route by steps, with sentences for text-to-speech (the last one says
    you have arrived)."""

    model_config = ConfigDict(populate_by_name=True)

    from_: str = Field(alias="from")
    to: str
    total_steps: int
    legs: list[RouteLeg]
    instructions: list[str]


class PlaceCandidate(BaseModel):
    tag: str
    name: str
    score: float = Field(description="the place's share of the evidence, 0..1")


class ImageMatch(BaseModel):
    image_id: int
    tag: str
    similarity: float = Field(description="tf-idf cosine similarity to the photo")
    inliers: int | None = Field(description="homography inliers; null when the image was not verified")
    view: int = Field(
        description="which photo of the request the image matched: 0 the current photo, 1.. the earlier ones, "
        "as sent. The list holds the current photo's matches, so with the sequence test the answer (the place "
        "on the best path through every photo) can differ from the place of these images"
    )


class AnswerEvidence(BaseModel):
    """What the confidence was computed from (a sequence's inliers: the mean over its views)."""

    best_inliers: float
    second_inliers: float
    vote_share: float
    views: int


class PhotoReport(BaseModel):
    """The current photo's quality (``app.vision.quality``)."""

    brightness: float = Field(description="mean grey level, 0..255")
    contrast: float = Field(description="standard deviation of the grey levels")
    blur: float = Field(description="blur effect, 0 (sharp) to 1 (flat)")
    keypoints: int
    fine_detail: float | None = Field(
        description="share of the keypoints at SIFT's finest scale, 0..1 (a sharp photo has about half, a "
        "blurred one few); null when not measured (a photo upscaled or described on a grid)"
    )
    problems: list[Literal["dark", "blurred", "little_detail"]] = Field(
        description="what makes the photo hard to place; empty for a good photo"
    )


class LocalizeAnswer(BaseModel):
    """Where the photo was taken. ``uncertain``: take another photo; ``not_found``: no
    verified match (then ``tag``, ``name`` and ``floor`` are null)."""

    status: Literal["localized", "uncertain", "not_found"]
    tag: str | None
    name: str | None
    floor: int | None
    confidence: float = Field(ge=0, le=1, description="the probability that tag is right")
    candidates: list[PlaceCandidate] = Field(
        description="up to 10 places: the answer first, then by score, each place's share of the evidence "
        "(with the sequence test, of the sequence's best path through the place)"
    )
    matches: list[ImageMatch]
    scorer: Literal["tfidf", "fabmap"]
    tests: dict[str, Any] = Field(description="per test, what it kept and what it rejected; 'applied' lists them")
    evidence: AnswerEvidence
    index_version: int
    keypoints: list[int] = Field(description="keypoints described in each photo, current first")
    photo: PhotoReport | None = Field(description="the current photo's quality")
    advice: str | None = Field(
        description="when the photo was not placed and has a problem: a sentence for "
        "text-to-speech on how to take a better one"
    )
    route: RouteOut | None = Field(None, description="present when a destination was given and the user was localized")
    timings_ms: dict[str, float]
