"""Ratio-test matching against float16 match codes and against the same codes widened to
float32 (what a ``MapIndex`` keeps in memory).

Loads one building's serving index (as a server does) and describes query frames of a
manifest as the endpoint does (``services.localization.describe``). For each frame it
takes the ``verify_top_n`` images the tf-idf ranking puts first (the candidates the
homography test verifies), and runs ``verify.batch_ratio_matches`` on them two ways:
with the stored float16 codes, unpacked per photo (the former way), and with
the widened codes read as codes (``codes=True``, the current way). The two run interleaved,
frame by frame, over several passes, so a drift of the machine's speed hits both alike.
Prints the mean wall time a frame for each and checks that every candidate got the same
matches. numpy's BLAS is limited to one thread, as in the server. Not a pass/fail test.

    python -m experiments.match_codes --database-url sqlite:////tmp/s6/wf-latency.db
        [--building ie-tower-dev] [--manifest ../shared/datasets/ie-tower-dev/manifest.csv]
        [--frames 80] [--passes 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from experiments.serving_index import add_index_arguments, open_serving_index, query_rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_index_arguments(parser)
    parser.add_argument("--frames", type=int, default=80, help="query frames, evenly spread (split=query)")
    parser.add_argument("--passes", type=int, default=5, help="timed passes over all frames")
    args = parser.parse_args()

    from app.services.localization import describe, localizer_config
    from app.vision import verify

    building_name, serving, settings = open_serving_index(args.database_url, args.building)
    index = serving.map_index
    config = localizer_config(settings)
    query_points, reference_points = config.verify.query_points, config.verify.reference_points

    cases = []
    for row in query_rows(args.manifest, args.frames):
        query = describe(serving, settings, [(row.path.name, row.path.read_bytes())])[0].query
        scores = index.inverted.score(query.vector)
        top = [int(r) for r in np.argsort(-scores, kind="stable")[: config.verify_top_n] if scores[r] > 0]
        widened = [index.descriptors[r][:reference_points] for r in top]
        stored = [w.astype(verify.CODE_DTYPE) for w in widened]  # exactly the blob's codes
        cases.append((np.ascontiguousarray(query.descriptors[:query_points]), stored, widened))

    ways = {
        "float16 codes, unpacked a photo at a time (former)": lambda q, stored, widened: verify.batch_ratio_matches(
            q, stored, config.verify.ratio
        ),
        "codes widened at load (current)": lambda q, stored, widened: verify.batch_ratio_matches(
            q, widened, config.verify.ratio, codes=True
        ),
    }
    seconds = dict.fromkeys(ways, 0.0)
    differing = 0
    for _ in range(max(1, args.passes)):
        for q, stored, widened in cases:
            results = []
            for name, way in ways.items():
                started = time.perf_counter()
                results.append(way(q, stored, widened))
                seconds[name] += time.perf_counter() - started
            differing += sum(not np.array_equal(a, b) for a, b in zip(*results, strict=True))
    frames = len(cases) * max(1, args.passes)
    print(
        f"{building_name}: {len(cases)} frames, {sum(len(c[1]) for c in cases)} candidates, "
        f"{max(1, args.passes)} passes"
    )
    for name, total in seconds.items():
        print(f"  {name}: {total / frames * 1000:.2f} ms a frame")
    before, now = seconds.values()
    print(
        f"  saved: {(before - now) / frames * 1000:.2f} ms a frame ({(before - now) / before:.1%}); "
        f"candidates with different matches: {differing}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
