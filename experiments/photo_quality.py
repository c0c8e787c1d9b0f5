"""Dark and blurred photos: how often they are placed, and what the answer says about them.

A blind user's photo may be taken with a finger over the lens, in a dim corridor, or
while walking on. Loads one building's serving index (as a server does), then asks each
query frame of a manifest (``split=query``, evenly spread) as it is and degraded at each
level below, re-encoded as JPEG (quality 90), through the endpoint's own path
(``services.localization.describe`` and ``answer``, every test that applies to one
photo):

- darkened: grey levels times 0.5 / 0.25 / 0.12 / 0.06 / 0.03, plus sensor noise (sigma 2);
- Gaussian blur, sigma 1 / 2 / 4 / 8 pixels at the frame's own size;
- horizontal motion blur, 9 / 17 / 33 / 65 pixels long.

Prints, per level: place top-1 (a row's ``matches`` when the manifest has them, else its
tag), the share ``localized``, the share ``localized`` and wrong, the share of photos
whose ``photo.problems`` name each problem, and the share of the answers not
``localized`` that carry ``advice``. Then, for every image of the manifest as it is, how
many ``services.localization.photo_quality`` gives each problem (on ie-tower-dev: bare
walls, as ``little_detail``; a few soft or smeared frames, as ``blurred``), and lists the
``blurred`` ones. Not a pass/fail test.

    python -m experiments.photo_quality --database-url sqlite:////tmp/gallery.db --building ie-gallery
        [--manifest ../shared/datasets/ie-tower-dev/manifest.csv] [--frames 133] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Callable

import numpy as np

from experiments.serving_index import add_index_arguments, open_building_graph, open_serving_index, query_rows

PROBLEMS = ("dark", "blurred", "little_detail")


def degradations(seed: int) -> list[tuple[str, Callable[[np.ndarray], np.ndarray]]]:
    """(name, BGR uint8 image -> BGR uint8 image) for every level, the original first."""
    import cv2

    rng = np.random.default_rng(seed)

    def darkened(factor: float) -> Callable[[np.ndarray], np.ndarray]:
        def apply(image: np.ndarray) -> np.ndarray:
            noisy = image.astype(np.float32) * factor + rng.normal(0.0, 2.0, image.shape)
            return np.clip(noisy, 0, 255).astype(np.uint8)

        return apply

    def moved(length: int) -> Callable[[np.ndarray], np.ndarray]:
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2, :] = 1.0 / length
        return lambda image: cv2.filter2D(image, -1, kernel)

    levels: list[tuple[str, Callable[[np.ndarray], np.ndarray]]] = [("as taken", lambda image: image)]
    levels += [(f"dark x{f:g}", darkened(f)) for f in (0.5, 0.25, 0.12, 0.06, 0.03)]
    levels += [(f"Gaussian {s:g} px", lambda image, s=s: cv2.GaussianBlur(image, (0, 0), s)) for s in (1, 2, 4, 8)]
    levels += [(f"motion {n} px", moved(n)) for n in (9, 17, 33, 65)]
    return levels


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_index_arguments(parser)
    parser.add_argument("--frames", type=int, default=133, help="query frames, evenly spread (split=query)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise of the darkened frames")
    args = parser.parse_args()

    import cv2

    from app.evaluation.manifest import read_manifest
    from app.services.localization import answer, describe, parse_tests, photo_quality, photo_recipe
    from app.vision import decode, features

    name, serving, settings = open_serving_index(args.database_url, args.building)
    graph = open_building_graph(args.database_url, name)
    rows = query_rows(args.manifest, args.frames)
    tests = parse_tests(None, 1)
    print(f"{name}: {serving.map_index.size} images; {len(rows)} questions")
    header = (
        f"{'photo':>14} {'top-1':>6} {'localized':>9} {'loc&wrong':>9} "
        + " ".join(f"{p:>13}" for p in PROBLEMS)
        + f" {'advice when not placed':>22}"
    )
    print(header)
    originals = [cv2.imread(str(row.path), cv2.IMREAD_COLOR) for row in rows]
    for level, degrade in degradations(args.seed):
        right = localized = wrong = unplaced = advised = 0
        flagged: Counter[str] = Counter()
        for row, image in zip(rows, originals, strict=True):
            ok, encoded = cv2.imencode(".jpg", degrade(image), [cv2.IMWRITE_JPEG_QUALITY, 90])
            if not ok:
                raise SystemExit(f"{row.path}: could not be encoded")
            views = describe(serving, settings, [(row.path.name, encoded.tobytes())])
            body = answer(serving, graph, settings, views, tests)
            correct = body["tag"] in row.accepted
            right += correct
            localized += body["status"] == "localized"
            wrong += body["status"] == "localized" and not correct
            flagged.update(body["photo"]["problems"])
            if body["status"] != "localized":
                unplaced += 1
                advised += body["advice"] is not None
        n = len(rows)
        print(
            f"{level:>14} {right / n:6.1%} {localized / n:9.1%} {wrong / n:9.1%} "
            + " ".join(f"{flagged[p] / n:13.1%}" for p in PROBLEMS)
            + f" {f'{advised}/{unplaced}':>22}",
            flush=True,
        )

    recipe = photo_recipe(serving, settings)
    every = list(read_manifest(args.manifest))
    flags: Counter[str] = Counter()
    blurred: list[tuple[str, float, float | None]] = []
    for row in every:
        gray = decode.decode_gray(row.path.read_bytes(), recipe.decode)
        described = features.extract(gray, recipe.features, on_grid=recipe.on_grid)
        photo = photo_quality(gray, described, recipe)
        flags.update(photo.problems)
        if "blurred" in photo.problems:
            blurred.append((str(row.path), photo.blur, photo.fine_detail))
    print(f"every image of the manifest as it is ({len(every)}): " + ", ".join(f"{p} {flags[p]}" for p in PROBLEMS))
    for path, blur, fine in blurred:
        print(f"  blurred: {path} (blur {blur}, fine detail {fine})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
