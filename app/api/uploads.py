"""Reading multipart uploads with a byte bound, shared by every route that takes files."""

from __future__ import annotations

from fastapi import UploadFile

from app.errors import PayloadTooLarge

__all__ = ["read_bounded"]


def read_bounded(upload: UploadFile, limit: int) -> bytes:
    """At most ``limit`` bytes of the upload, or 413 without reading the rest."""
    name = upload.filename or "file"
    if upload.size is not None and upload.size > limit:
        raise PayloadTooLarge(f"{name}: file is {upload.size} bytes; the limit is {limit}")
    upload.file.seek(0)
    data = upload.file.read(limit + 1)
    if len(data) > limit:
        raise PayloadTooLarge(f"{name}: file is over the limit of {limit} bytes")
    return data
