from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["UploadedImage", "UploadResponse", "ImageOut", "ImageList"]


class UploadedImage(BaseModel):
    id: int = Field(description="the image's id")
    tag: str = Field(description="the place the image belongs to")
    keypoints: int = Field(description="SIFT keypoints extracted from it")
    walk: str | None = Field(default=None, description="the walk it belongs to, if any")
    order: int | None = Field(default=None, description="its position in the walk")
    duplicate: bool = Field(
        default=False, description="true: the same bytes were already stored, and this is that image"
    )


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

    images: list[UploadedImage] = Field(description="the stored images, in the order of the files sent")


class ImageOut(BaseModel):
    id: int = Field(description="the image's id")
    tag: str = Field(description="the place the image belongs to")
    walk: str | None = Field(description="the walk it belongs to, if any")
    order: int | None = Field(description="its position in the walk")
    content_type: str = Field(description="image/jpeg or image/png")
    width: int = Field(description="width in pixels, as uploaded")
    height: int = Field(description="height in pixels, as uploaded")
    byte_size: int = Field(description="size of the uploaded file in bytes")
    sha256: str = Field(description="SHA-256 of the uploaded bytes, hex")
    keypoints: int = Field(description="SIFT keypoints extracted from it")
    created_at: datetime = Field(description="when it was uploaded")


class ImageList(BaseModel):
    images: list[ImageOut] = Field(description="the images, by id")
