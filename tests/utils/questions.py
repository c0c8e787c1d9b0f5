"""Localize requests that exercise every kind of answer, for "answers identically" checks."""

from __future__ import annotations

from tests.utils import scenes

Files = list[tuple[str, tuple[str, bytes, str]]]


def probe_questions(info, seed: int) -> list[Files]:
    """Requests' files for a ``TrainedBuilding``: one view of each place, a photo from
    elsewhere, and a 2-photo sequence of the last place."""

    def jpeg(image) -> tuple[str, bytes, str]:
        return ("q.jpg", scenes.encode_jpeg(image), "image/jpeg")

    singles = [[("images", jpeg(scenes.view(info.textures[tag], seed=seed + i)[0]))] for i, tag in enumerate(info.tags)]
    elsewhere = [("images", jpeg(scenes.view(scenes.place_texture(seed + 77_000), seed=5)[0]))]
    sequence = [("images", jpeg(view)) for view in scenes.sequence(info.textures[info.tags[-1]], seed + 4000, 2)]
    return [*singles, elsewhere, sequence]
