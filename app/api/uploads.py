"""Reading multipart uploads with a byte bound, shared by every route that takes files."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

from fastapi import File, UploadFile

from app.errors import InvalidInput, PayloadTooLarge

__all__ = ["PhotosPart", "PhotoPart", "check_size", "read_bounded", "photo_uploads"]

#: The photos of a localize-like request: ``images`` (1 to 5) or one ``image``.
PhotosPart = Annotated[
    list[UploadFile] | None,
    File(description="1 to 5 photos: the current view first, then the views just before it, most recent first"),
]
PhotoPart = Annotated[UploadFile | None, File(description="a single photo (alternative to 'images')")]


def check_size(upload: UploadFile, limit: int) -> None:
    """413 when the multipart parser already counted more than ``limit`` bytes; reads nothing."""
    if upload.size is not None and upload.size > limit:
        raise PayloadTooLarge(f"{upload.filename or 'file'}: file is {upload.size} bytes; the limit is {limit}")


def read_bounded(upload: UploadFile, limit: int) -> bytes:
    """At most ``limit`` bytes of the upload, or 413 without reading the rest."""
    check_size(upload, limit)
    name = upload.filename or "file"
    upload.file.seek(0)
    data = upload.file.read(limit + 1)
    if len(data) > limit:
        raise PayloadTooLarge(f"{name}: file is over the limit of {limit} bytes")
    return data


def photo_uploads(
    images: list[UploadFile] | None, image: UploadFile | None, limit: int, check_count: Callable[[int], None]
) -> list[UploadFile]:
    """The photos of ``PhotosPart`` and ``PhotoPart``, current first, their number passed by
    ``check_count`` and each at most ``limit`` bytes as counted so far (nothing is read)."""
    if image is not None and images:
        # Which of the two is the current view would be a guess, and a wrong guess is a wrong answer.
        raise InvalidInput("send the photos either as 'images' (1 to 5 files) or one as 'image', not both")
    uploads = list(images or []) + ([image] if image is not None else [])
    check_count(len(uploads))
    for upload in uploads:
        check_size(upload, limit)
    return uploads
