"""OpenAPI document adjustments shared by the fuzz test and ``bench/fuzz.py``."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

__all__ = ["files_as_files", "schema_properties"]


def schema_properties(document: dict[str, Any]) -> Iterator[tuple[str, dict[str, Any], str, dict[str, Any]]]:
    """(model name, model, property name, property) for every property of every component schema."""
    for model_name, model in document.get("components", {}).get("schemas", {}).items():
        for name, prop in (model.get("properties") or {}).items():
            yield model_name, model, name, prop


def files_as_files(document: dict[str, Any]) -> dict[str, Any]:
    """Optional file fields (``UploadFile | None``) are documented as ``anyOf: [binary, null]``,
    which schemathesis sends as plain form fields (no filename), so the server never sees a file:
    for the fuzz, such a property is documented as its file branch alone (it stays optional).
    Changes ``document`` in place and returns it."""
    for _, model, name, prop in list(schema_properties(document)):
        branches = prop.get("anyOf") or []
        files = [b for b in branches if b.get("format") == "binary" or (b.get("items") or {}).get("format") == "binary"]
        if files and all(b in files or b == {"type": "null"} for b in branches):
            rest = {k: v for k, v in prop.items() if k != "anyOf"}
            model["properties"][name] = {**rest, **files[0]}
    return document
