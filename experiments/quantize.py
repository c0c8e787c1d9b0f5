"""Word assignment of photos: exact search against the HNSW graph at several beam widths.

Loads one building's serving index (as a server does), extracts SIFT from query frames
of a manifest as the endpoint does (``services.localization.photo_recipe``: the index's
recorded feature settings and the query keypoint cap), then times ``Quantizer.assign`` on
each frame's RootSIFT for every width: CPU time (``time.process_time``, all threads) and wall
time per frame, and the share of descriptors given the same word as exact search. numpy's
BLAS is limited to one thread and glibc keeps freed memory, as in the server; faiss
keeps its own threads. Not a pass/fail test.

    python -m experiments.quantize --database-url sqlite:////tmp/s6/wf-latency.db
        [--building ie-tower-dev] [--manifest ../shared/datasets/ie-tower-dev/manifest.csv]
        [--frames 60] [--widths 0,16,32,64] [--repeat 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from experiments.serving_index import add_index_arguments, open_serving_index, query_rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_index_arguments(parser)
    parser.add_argument("--frames", type=int, default=60, help="query frames, evenly spread (split=query)")
    parser.add_argument("--widths", default="0,16,32,64", help="beam widths; 0 is exact search")
    parser.add_argument("--repeat", type=int, default=2, help="timed passes per width (the last is reported)")
    args = parser.parse_args()

    from app.services.localization import photo_recipe
    from app.vision import decode, features

    name, serving, settings = open_serving_index(args.database_url, args.building)
    quantizer = serving.map_index.quantizer

    rows = query_rows(args.manifest, args.frames)
    recipe = photo_recipe(serving, settings)  # a tf-idf photo's decode and SIFT settings
    rootsift = [
        features.root_sift(
            features.extract(
                decode.decode_gray(row.path.read_bytes(), recipe.decode), recipe.features, on_grid=recipe.on_grid
            ).descriptors
        )
        for row in rows
    ]
    rootsift = [x for x in rootsift if x.shape[0]]
    exact = [quantizer.assign(x) for x in rootsift]
    quantizer.build_graph()
    print(
        f"{name}: {quantizer.size} words; {len(rootsift)} frames, median "
        f"{statistics.median(x.shape[0] for x in rootsift):.0f} descriptors a frame"
    )
    print(f"{'search':>16} {'CPU p50':>9} {'wall p50':>9} {'same word':>10}")
    for width in (int(w) for w in args.widths.split(",") if w.strip()):
        for _ in range(max(1, args.repeat)):
            cpu, wall, same, total = [], [], 0, 0
            for x, truth in zip(rootsift, exact):
                c0, w0 = time.process_time(), time.perf_counter()
                words = quantizer.assign(x, width)
                wall.append((time.perf_counter() - w0) * 1000)
                cpu.append((time.process_time() - c0) * 1000)
                same += int((words == truth).sum())
                total += truth.size
        name = "exact" if width == 0 else f"HNSW ef {width}"
        print(
            f"{name:>16} {statistics.median(cpu):7.2f} ms {statistics.median(wall):7.2f} ms {same / max(1, total):9.2%}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
