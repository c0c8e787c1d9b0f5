"""Checks on the text a mapper names things with (building names, place tags and names)."""

from __future__ import annotations

import unicodedata

__all__ = ["control_character", "format_character"]

_NAMES = {0x00: "NUL", 0x09: "tab", 0x0A: "line feed", 0x0D: "carriage return", 0x1B: "escape"}


def control_character(text: str) -> str | None:
    """The first control character of ``text``, described for an error message
    (``"U+0000 (NUL)"``), or None. Such a character is never meant in a name: SQLite stores
    it as given, PostgreSQL refuses a NUL, and a screen reader speaks it oddly."""
    for c in text:
        if unicodedata.category(c) == "Cc":
            code = ord(c)
            return f"U+{code:04X}" + (f" ({_NAMES[code]})" if code in _NAMES else "")
    return None


def format_character(text: str) -> str | None:
    """The first invisible format character of ``text`` (Unicode category Cf: zero-width
    spaces and joiners, bidirectional overrides such as U+202E, byte-order marks), described
    for an error message (``"U+202E (RIGHT-TO-LEFT OVERRIDE)"``), or None. In an identifier
    it is never meant: ``a\u200bb`` shows and sounds as ``ab``, and U+202E shows text reversed."""
    for c in text:
        if unicodedata.category(c) == "Cf":
            return f"U+{ord(c):04X} ({unicodedata.name(c, 'format character')})"
    return None
