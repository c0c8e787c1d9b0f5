"""The phone app's answers: ``POST .../localize`` and ``GET .../route``.

``services.localization`` builds these bodies as plain dicts. The localize route renders
its body without validating it (that cost a thread-pool hop a request), so for it these
models are the documentation in ``/openapi.json``; the fuzz test
(``tests/api/test_fuzz.py``) checks the real answers against that document.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "RouteLeg",
    "RouteOut",
    "PlaceCandidate",
    "ImageMatch",
    "AnswerEvidence",
    "PhotoReport",
    "PhotoAlone",
    "LocalizeHints",
    "LocalizeAnswer",
]


#: A route as ``GET .../route`` answers it, for the documents' examples.
ROUTE_EXAMPLE: dict[str, Any] = {
    "from": "floor3/lift",
    "to": "floor3/cafe",
    "total_steps": 36,
    "legs": [
        {"from": "floor3/lift", "to": "floor3/hallway", "steps": 12, "via": "walk"},
        {"from": "floor3/hallway", "to": "floor3/cafe", "steps": 24, "via": "walk"},
    ],
    "instructions": [
        "Walk about 12 steps to Floor 3 hallway.",
        "Walk about 24 steps to Floor 3 cafe.",
        "You have arrived at Floor 3 cafe.",
    ],
}


class RouteLeg(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    from_: str = Field(alias="from", description="the tag this leg starts at")
    to: str = Field(description="the tag this leg ends at")
    steps: int = Field(description="walking steps of this leg")
    via: str = Field(description="walk, stairs or elevator")


class RouteOut(BaseModel):
    """The shortest route by steps, with sentences for text-to-speech (the last one says
    you have arrived)."""

    model_config = ConfigDict(
        populate_by_name=True,
        json_schema_extra={"examples": [ROUTE_EXAMPLE]},
    )

    from_: str = Field(alias="from", description="the tag the route starts at")
    to: str = Field(description="the tag the route ends at")
    total_steps: int = Field(description="walking steps of the whole route; 0 when from and to are the same place")
    legs: list[RouteLeg] = Field(description="the links walked, in order; empty when already there")
    instructions: list[str] = Field(description="the sentences to speak, in order; the last says you have arrived")


class PlaceCandidate(BaseModel):
    tag: str = Field(description="the place's tag")
    name: str = Field(description="the place's name")
    score: float = Field(description="the place's share of the evidence, 0..1")


class ImageMatch(BaseModel):
    image_id: int = Field(description="the mapped image's id")
    tag: str = Field(description="the place the image was taken at")
    similarity: float = Field(description="tf-idf cosine similarity to the photo")
    inliers: int | None = Field(description="homography inliers; null when the image was not verified")
    view: int = Field(
        description="which photo of the request the image matched: 0 the current photo, 1.. the earlier ones, "
        "as sent. The list holds the current photo's matches, so with the sequence test the answer (the place "
        "on the best path through every photo) can differ from the place of these images"
    )


class AnswerEvidence(BaseModel):
    """What the confidence was computed from (a sequence's inliers: the mean over its views)."""

    best_inliers: float = Field(description="homography inliers of the answer's best-matching image")
    second_inliers: float = Field(description="homography inliers of the best image of any other place")
    vote_share: float = Field(description="the answer's share of the place votes, 0..1")
    views: int = Field(description="photos combined (1 for a single photo)")


class PhotoReport(BaseModel):
    """The current photo's quality (``app.vision.quality``)."""

    brightness: float = Field(description="mean grey level, 0..255")
    contrast: float = Field(description="standard deviation of the grey levels")
    blur: float = Field(description="blur effect, 0 (sharp) to 1 (flat)")
    keypoints: int = Field(description="SIFT keypoints described in the photo")
    fine_detail: float | None = Field(
        description="share of the keypoints at SIFT's finest scale, 0..1 (a sharp photo has about half, a "
        "blurred one few); null when not measured (a photo upscaled or described on a grid)"
    )
    problems: list[Literal["dark", "blurred", "little_detail"]] = Field(
        description="what makes the photo hard to place; empty for a good photo"
    )


class PhotoAlone(BaseModel):
    status: Literal["localized", "uncertain", "not_found"] = Field(description="the photo's status without the hints")
    tag: str | None = Field(description="the photo's place without the hints")
    confidence: float = Field(ge=0, le=1, description="its confidence without the hints")


class LocalizeHints(BaseModel):
    """The hints a localize request gave, and what they did."""

    floor: int | None = Field(description="the floor given")
    near: str | None = Field(description="the tag of the place given as near")
    places: int = Field(description="how many places the hints allow")
    photo_alone: PhotoAlone = Field(description="the answer the photo alone gave")
    excluded: bool = Field(description="whether the hints ruled out the photo alone's place")
    restricted: bool = Field(description="whether the photo was localized again among the allowed places only")


class LocalizeAnswer(BaseModel):
    """Where the photo was taken. ``uncertain``: take another photo; ``not_found``: no
    verified match (then ``tag``, ``name`` and ``floor`` are null)."""

    # A real answer (tags renamed) for a photo at the lift with destination=cafe.
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "status": "localized",
                    "tag": "floor3/lift",
                    "name": "Floor 3 lift",
                    "floor": 3,
                    "confidence": 0.9913,
                    "candidates": [{"tag": "floor3/lift", "name": "Floor 3 lift", "score": 1.0}],
                    "matches": [
                        {"image_id": 12, "tag": "floor3/lift", "similarity": 0.8765, "inliers": 257, "view": 0},
                        {"image_id": 13, "tag": "floor3/lift", "similarity": 0.8661, "inliers": 242, "view": 0},
                    ],
                    "scorer": "tfidf",
                    "tests": {
                        "applied": ["homography", "query_expansion", "graph"],
                        "homography": {"checked": 5, "kept": 2, "rejected": 3, "early_exit": True},
                        "query_expansion": {
                            "mode": "average",
                            "seeds": 0,
                            "added": 0,
                            "rejected": 0,
                            "skipped": "an image of the top 5 verified with 40 inliers or more",
                        },
                        "graph": {
                            "kept_tags": ["floor3/lift"],
                            "rejected_tags": [],
                            "rejected_images": 0,
                            "winner": "floor3/lift",
                        },
                    },
                    "evidence": {"best_inliers": 257.0, "second_inliers": 7.0, "vote_share": 1.0, "views": 1},
                    "index_version": 1,
                    "keypoints": [539],
                    "photo": {
                        "brightness": 149.1,
                        "contrast": 48.0,
                        "blur": 0.205,
                        "keypoints": 539,
                        "fine_detail": 0.618,
                        "problems": [],
                    },
                    "advice": None,
                    "route": ROUTE_EXAMPLE,
                    "timings_ms": {
                        "decode": 1.5,
                        "features": 540.53,
                        "rank": 20.74,
                        "homography": 68.09,
                        "decide": 0.04,
                        "answer": 90.02,
                        "total": 669.38,
                    },
                }
            ]
        }
    )

    status: Literal["localized", "uncertain", "not_found"] = Field(
        description="localized: the answer is confident; uncertain: take another photo; not_found: no verified match"
    )
    tag: str | None = Field(description="the place's tag; null when not_found")
    name: str | None = Field(description="the place's name, to speak; null when not_found")
    floor: int | None = Field(description="the place's floor; null when not_found or not given in the graph")
    confidence: float = Field(ge=0, le=1, description="the probability that tag is right")
    candidates: list[PlaceCandidate] = Field(
        description="up to 10 places: the answer first, then by score, each place's share of the evidence "
        "(with the sequence test, of the sequence's best path through the place)"
    )
    matches: list[ImageMatch] = Field(description="the mapped images most alike to the photo, best first")
    scorer: Literal["tfidf", "fabmap"] = Field(description="the scorer that ranked the images")
    tests: dict[str, Any] = Field(description="per test, what it kept and what it rejected; 'applied' lists them")
    evidence: AnswerEvidence = Field(description="what the confidence was computed from")
    index_version: int = Field(description="the version of the index that answered")
    keypoints: list[int] = Field(description="keypoints described in each photo, current first")
    photo: PhotoReport | None = Field(description="the current photo's quality")
    advice: str | None = Field(
        description="when the photo was not placed and has a problem: a sentence for "
        "text-to-speech on how to take a better one"
    )
    route: RouteOut | None = Field(None, description="present when a destination was given and the user was localized")
    hints: LocalizeHints | None = Field(None, description="present when floor or near was given")
    timings_ms: dict[str, float] = Field(description="milliseconds per stage of the answer, and total")
