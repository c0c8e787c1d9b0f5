"""names.control_character against the characters a name may and may not hold."""

from __future__ import annotations

import pytest

from app.services.names import control_character


@pytest.mark.parametrize(
    "text, found",
    [
        ("Floor 10 hallway", None),
        ("Café, 2ᵉ étage — salle 12", None),
        ("\u200dزمین", None),  # a joiner is a format character (Cf), not a control one
        ("Hall\x00", "U+0000 (NUL)"),
        ("Line\nbreak", "U+000A (line feed)"),
        ("Tab\there", "U+0009 (tab)"),
        ("\x7f", "U+007F"),
        ("\x85next line", "U+0085"),
        ("a\tb\x00c", "U+0009 (tab)"),  # the first of several, as the error message says
        ("\x1b[2J\nCafe", "U+001B (escape)"),
    ],
)
def test_control_character_names_the_first_one(text, found):
    assert control_character(text) == found
