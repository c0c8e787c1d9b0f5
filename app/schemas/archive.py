"""The building archive's manifest (``manifest.json``) and the import answer.

The manifest is a file format as much as an API body, so it is strict: unknown
fields are refused (a typo must not silently drop data) and every member it names
must be a relative path inside the archive. ``app.services.archive`` reads and
writes it; the layout is described there.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator

from app.models.image import MAX_WALK_ORDER
from app.schemas.graph import GraphIn

__all__ = [
    "ARCHIVE_FORMAT",
    "ArchiveFile",
    "ArchiveBuilding",
    "ArchiveFeatures",
    "ArchiveImage",
    "ArchiveVocabulary",
    "ArchiveIndex",
    "ArchiveManifest",
    "ImportedBuilding",
]

#: The value of the manifest's ``format`` field.
ARCHIVE_FORMAT = "wayfinder.building"

_SHA256 = r"^[0-9a-f]{64}$"
# Bounds that keep every number storable in a 32-bit database column.
_MAX_INT = 2**31 - 1
_MAX_SIDE = 1_000_000


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _member_path(value: str) -> str:
    """A member name as the archive stores it: relative, forward slashes, no ``..``."""
    parts = value.split("/")
    if (
        not value
        or value.startswith("/")
        or "\\" in value
        or ":" in value
        or any(part in ("", ".", "..") for part in parts)
    ):
        raise ValueError(f"{value!r} is not a safe relative member path")
    return value


MemberPath = Annotated[str, AfterValidator(_member_path)]


class ArchiveFile(_Strict):
    """A member's uncompressed size and checksum, verified on import."""

    size: int = Field(ge=0, le=_MAX_INT)
    sha256: str = Field(pattern=_SHA256)


class ArchiveBuilding(_Strict):
    name: str = Field(min_length=1, max_length=200)
    created_at: datetime | None = None


class ArchiveFeatures(_Strict):
    """An image's stored SIFT: raw float32 (n, 2) keypoints and uint8 (n, 128) descriptors."""

    n_keypoints: int = Field(ge=0, le=_MAX_INT)
    analysed_width: int = Field(gt=0, le=_MAX_SIDE)
    analysed_height: int = Field(gt=0, le=_MAX_SIDE)
    config: dict[str, Any] = Field(default_factory=dict)
    keypoints: MemberPath
    descriptors: MemberPath


class ArchiveImage(_Strict):
    """One mapped image. ``source_id`` is its id in the exporting database: the index
    blob refers to images by it, and import maps it to the new id."""

    source_id: int = Field(ge=0, le=_MAX_INT)
    tag: str = Field(min_length=1, max_length=200)
    walk: str | None = Field(default=None, max_length=200)
    order: int | None = Field(default=None, ge=0, le=MAX_WALK_ORDER)
    content_type: Literal["image/jpeg", "image/png"]
    width: int = Field(gt=0, le=_MAX_SIDE)
    height: int = Field(gt=0, le=_MAX_SIDE)
    byte_size: int = Field(ge=0, le=_MAX_INT)
    sha256: str = Field(pattern=_SHA256)
    created_at: datetime | None = None
    content: MemberPath
    features: ArchiveFeatures | None = None


class ArchiveVocabulary(_Strict):
    """k-means centroids as raw float32 (size, 128) bytes, with the recipe that trained them."""

    size: int = Field(gt=0, le=_MAX_INT)
    n_descriptors: int = Field(ge=0, le=_MAX_INT)
    config: dict[str, Any] = Field(default_factory=dict)
    centroids: MemberPath


class ArchiveIndex(_Strict):
    """The serving index: ``MapIndex.to_bytes()`` as stored (without keypoints and match
    codes, which import recomputes from the features), with its record's fields."""

    version: int = Field(ge=1, le=_MAX_INT)
    created_at: datetime | None = None
    n_images: int = Field(ge=0, le=_MAX_INT)
    config: dict[str, Any] = Field(default_factory=dict)
    blob: MemberPath
    image_key: Literal["source_id"] = "source_id"
    vocabulary: ArchiveVocabulary


class ArchiveManifest(_Strict):
    format: Literal["wayfinder.building"]
    format_version: int
    exported_at: datetime | None = None
    schema_revision: str | None = None
    building: ArchiveBuilding
    graph: GraphIn
    images: list[ArchiveImage]
    index: ArchiveIndex | None = None
    files: dict[str, ArchiveFile]

    @field_validator("files")
    @classmethod
    def _safe_names(cls, value: dict[str, ArchiveFile]) -> dict[str, ArchiveFile]:
        for name in value:
            _member_path(name)
        return value


class ImportedBuilding(BaseModel):
    """``POST /v1/buildings/import``: the new building, and what came with it."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": 4,
                    "name": "IE Tower",
                    "image_count": 1528,
                    "node_count": 59,
                    "index_version": 3,
                    "vocabulary_size": 10000,
                    "source_name": "IE Tower",
                }
            ]
        }
    )

    id: int = Field(description="the new building's id")
    name: str = Field(description="the new building's name")
    image_count: int = Field(description="images imported")
    node_count: int = Field(description="places in the imported graph")
    index_version: int | None = Field(description="the imported serving index's version; null when it had none")
    vocabulary_size: int | None = Field(description="visual words of the imported index; null without one")
    source_name: str = Field(description="the building's name in the archive")
