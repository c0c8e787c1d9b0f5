"""Accuracy of photos sent at other sizes than the map's images were taken at.

A phone app may send a reduced photo (a 320 px preview to save data) or an upscaled one.
Loads one building's serving index (as a server does), then asks each query frame of a
manifest (``split=query``, evenly spread) re-encoded with its long side at each of
``--sizes`` (``cv2.INTER_AREA`` down, ``cv2.INTER_CUBIC`` up; JPEG quality 90), through the
endpoint's own path (``services.localization.describe`` and ``answer``, every test that
applies to one photo). Prints, per size: the median keypoints a photo, place top-1 (a
row's ``matches`` when the manifest has them, e.g. Corridor's +-2 frames, else its tag),
the share ``localized`` and the share ``localized`` and wrong. Not a pass/fail test.

    python -m experiments.photo_sizes --database-url sqlite:////tmp/gallery.db --building ie-gallery
        [--manifest ../shared/datasets/ie-tower-dev/manifest.csv] [--frames 133]
        [--sizes 1280,640,400,320,240]
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from experiments.serving_index import add_index_arguments, open_building_graph, open_serving_index, query_rows


def resized_jpeg(path: Path, long_side: int) -> bytes:
    """The image at ``path`` with its long side at ``long_side`` pixels, as JPEG bytes."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise SystemExit(f"{path}: not an image")
    scale = long_side / max(image.shape[:2])
    if scale != 1:
        size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC)
    ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise SystemExit(f"{path}: could not be encoded")
    return encoded.tobytes()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_index_arguments(parser)
    parser.add_argument("--frames", type=int, default=133, help="query frames, evenly spread (split=query)")
    parser.add_argument("--sizes", default="1280,640,400,320,240", help="long sides in pixels")
    args = parser.parse_args()

    from app.services.localization import answer, describe, parse_tests, photo_recipe

    name, serving, settings = open_serving_index(args.database_url, args.building)
    graph = open_building_graph(args.database_url, name)
    rows = query_rows(args.manifest, args.frames)
    tests = parse_tests(None, 1)
    recipe = photo_recipe(serving, settings)
    print(
        f"{name}: {serving.map_index.size} images, grid share {serving.map_index.grid_share:.2f}; "
        f"photos described {'on the grid' if recipe.on_grid else 'at detections'}; {len(rows)} questions"
    )
    print(f"{'long side':>9} {'keypoints':>9} {'top-1':>7} {'localized':>9} {'loc&wrong':>9}")
    for long_side in (int(s) for s in args.sizes.split(",") if s.strip()):
        keypoints, right, localized, wrong = [], 0, 0, 0
        for row in rows:
            views = describe(serving, settings, [(row.path.name, resized_jpeg(row.path, long_side))])
            body = answer(serving, graph, settings, views, tests)
            keypoints.append(views[0].keypoints)
            correct = body["tag"] in row.accepted
            right += correct
            localized += body["status"] == "localized"
            wrong += body["status"] == "localized" and not correct
        n = max(1, len(rows))
        print(
            f"{long_side:>9} {statistics.median(keypoints):>9.0f} {100 * right / n:>6.1f}% "
            f"{100 * localized / n:>8.1f}% {100 * wrong / n:>8.1f}%",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
