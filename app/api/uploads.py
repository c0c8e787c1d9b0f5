"""Reading multipart uploads with a byte bound, shared by every route that takes files."""

from __future__ import annotations

from fastapi import UploadFile

from app.errors import PayloadTooLarge

__all__ = ["check_size", "read_bounded"]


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
