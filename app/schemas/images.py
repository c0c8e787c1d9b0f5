from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict

__all__ = ["UploadedImage", "UploadResponse", "ImageOut", "ImageList"]


class UploadedImage(BaseModel):
    id: int
    tag: str
    keypoints: int
    walk: str | None = None
    order: int | None = None
    duplicate: bool = False


class UploadResponse(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "images": [
                        {
                            "id": 12,
                            "tag": "floor3/lift",
                            "keypoints": 1874,
                            "walk": "w1",
                            "order": 1,
                            "duplicate": False,
                        }
                    ]
                }
            ]
        }
    )

    images: list[UploadedImage]


class ImageOut(BaseModel):
    id: int
    tag: str
    walk: str | None
    order: int | None
    content_type: str
    width: int
    height: int
    byte_size: int
    sha256: str
    keypoints: int
    created_at: datetime


class ImageList(BaseModel):
    images: list[ImageOut]
