"""What a new walk's photo can tell at best: every held-out frame verified against its floor.

For the journey protocol's ``heldout`` variant (``journeys.journey_split``), each held-out frame
is verified (``verify.verify_candidates``: the localizer's ratio test and homography, every
keypoint kept rather than the first 500 and 1000) against every ``--step``-th gallery image of every place on its own floor, not only the shortlist retrieval
gives. Per place of the held-out frames it prints how often the true place has the most inliers
(against chance, one over the floor's places), the mean best inliers of the true place and of the
best other place, and how often the true place leads by ``--margin`` inliers or more. The localizer
asks 12 inliers of a verified image: a frame whose true place stays under that against every
image of its floor is beyond any weighting of this pipeline's evidence (docs/decisions/0043).

    python -m experiments.floor_verify --step 2
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from app.evaluation.journeys import journey_split
from app.evaluation.manifest import read_manifest
from app.vision import features, verify
from app.vision.decode import decode_gray

#: As the README's commands: run from the repository root, the datasets beside it.
DATASET = Path("../shared/datasets/ie-tower-dev")
#: The localizer's verification with no keypoint cap: the best any photo can do here.
UNCAPPED = verify.VerifyConfig(query_points=0, reference_points=0, workers=2)


def _described(path: Path, cache: dict[Path, tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints (N, 2) float32, RootSIFT descriptors (N, 128) float32) of one image, kept."""
    if path not in cache:
        found = features.extract(decode_gray(path.read_bytes()))
        cache[path] = (found.keypoints, features.root_sift(found.descriptors))
    return cache[path]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--manifest", default=str(DATASET / "manifest.csv"))
    parser.add_argument("--graph", default=str(DATASET / "graph.json"))
    parser.add_argument("--step", type=int, default=2, help="every n-th gallery image of each place")
    parser.add_argument("--margin", type=int, default=5)
    parser.add_argument("--json", help="write each frame's best inliers per place here")
    args = parser.parse_args(argv)

    gallery, frames = journey_split(read_manifest(Path(args.manifest)), "heldout")
    floor_of = {n["tag"]: n["floor"] for n in json.loads(Path(args.graph).read_text(encoding="utf-8"))["nodes"]}
    by_place: dict[str, list[Path]] = defaultdict(list)
    for row in gallery:
        by_place[row.tag].append(row.path)
    cache: dict[Path, tuple[np.ndarray, np.ndarray]] = {}
    kept: list[dict] = []
    for row in frames:
        query_points, query_descriptors = _described(row.path, cache)
        best: dict[str, int] = {}
        for tag, paths in by_place.items():
            if floor_of.get(tag) != floor_of.get(row.tag):
                continue
            candidates = [_described(path, cache) for path in paths[:: args.step]]
            inliers = verify.verify_candidates(
                query_points, query_descriptors, [c[0] for c in candidates], [c[1] for c in candidates], UNCAPPED
            )
            best[tag] = int(inliers.max(initial=0))
        kept.append({"path": str(row.path), "tag": row.tag, "best": best})

    print(
        "| held-out place | frames | places on its floor | true place first % | its inliers | best other's | leads by the margin % |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for tag in sorted({k["tag"] for k in kept}):
        mine = [k for k in kept if k["tag"] == tag]
        first = leads = 0
        own: list[int] = []
        other: list[int] = []
        for k in mine:
            rivals = [v for t, v in k["best"].items() if t != tag] or [0]
            own.append(k["best"].get(tag, 0))
            other.append(max(rivals))
            first += own[-1] > other[-1]
            leads += own[-1] - other[-1] >= args.margin
        n = len(mine)
        print(
            f"| {tag} | {n} | {len(mine[0]['best'])} | {100 * first / n:.0f} | {np.mean(own):.1f} | "
            f"{np.mean(other):.1f} | {100 * leads / n:.0f} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(kept) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
