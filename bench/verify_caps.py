"""What capping the keypoints that geometric verification matches costs and saves.

Builds the ie-tower-dev stride map once (in process, default settings, the split of
``wayfinder eval --protocol stride --sequence 3``, so the questions are the README table's). Then
for each variant below it refits the confidence model on the map with that variant
(``calibration.self_calibrate``, as training does) and localizes every single-photo question with
homography, query expansion and the graph test, through ``services.localization.answer`` (the
endpoint's code path). Features are extracted once per photo. The time is the answer after them
(the pipeline, the decision and the response body), one question at a time.
Prints place and floor top-1, the share localized, the precision of ``localized``, ECE (from
``app.evaluation.metrics.summarize``, as in ``wayfinder eval``) and the answer time's p50 and
p95 per variant. Not a pass/fail test.

    python bench/verify_caps.py [--dataset DIR] [--variants a,b,...]

Variants: ``uncapped`` (every keypoint, the top 30 verified: the defaults before the caps),
``default`` (the current defaults: the 500 strongest query keypoints against the 1000 strongest of
each of the top 30), ``top20`` (the caps, with 20 verified), ``q300`` (300 query keypoints),
``r500`` (500 keypoints a candidate), ``q400``, ``r700`` and ``q400r700`` (between those and the
defaults).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration_sampling import chosen_variants, read_dataset  # noqa: E402

VARIANTS: dict[str, dict] = {
    "uncapped": {"verify": {"query_points": 0, "reference_points": 0}},
    "default": {},
    "top20": {"verify_top_n": 20},
    "q300": {"verify": {"query_points": 300}},
    "r500": {"verify": {"reference_points": 500}},
    "q400": {"verify": {"query_points": 400}},
    "r700": {"verify": {"reference_points": 700}},
    "q400r700": {"verify": {"query_points": 400, "reference_points": 700}},
}
TESTS = ("homography", "query_expansion", "graph")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dataset", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ie-tower-dev"
    )
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names of VARIANTS")
    args = parser.parse_args()
    names = chosen_variants(parser, args.variants, VARIANTS)

    from app.evaluation.metrics import summarize
    from app.evaluation.protocols import PROTOCOLS
    from app.evaluation.runner import InProcess, to_answer
    from app.services.localization import adjacency, answer, localizer_config
    from app.vision import calibration

    graph_doc, rows, floor_of = read_dataset(args.dataset)
    split = PROTOCOLS["stride"](rows, sequence=3)
    backend = InProcess(progress=False)
    try:
        backend.build(graph_doc, split.gallery, None)
        serving, settings = backend.serving, backend.settings
        index, adjacent = serving.map_index, adjacency(backend.graph)
        views = [backend._view(q.current) for q in split.questions]
        fitted = index.calibration
        base = localizer_config(settings)
        print(f"{len(split.gallery)} mapped images, {len(views)} questions", file=sys.stderr)
        for name in names:
            options = dict(VARIANTS[name])
            verify = dataclasses.replace(base.verify, **options.pop("verify", {}))
            config = dataclasses.replace(base, **options, verify=verify)
            started = time.perf_counter()
            index.calibration = calibration.self_calibrate(index, adjacent, config)
            calibrate_s = time.perf_counter() - started
            answers, times = [], []
            for question, view in zip(split.questions, views, strict=True):
                clock = time.perf_counter()
                body = answer(serving, backend.graph, settings, [view], TESTS, config=config)
                times.append((time.perf_counter() - clock) * 1000)
                answers.append(to_answer(question.current, body, floor_of))
            m = summarize(answers)["metrics"]
            print(
                f"{name:9s} place top-1 {m['place_top1']:.1%} floor top-1 {m['floor_top1']:.1%} "
                f"localized {m['share_localized']:.1%} precision {m.get('precision_when_localized') or 0.0:.1%} "
                f"ECE {m['ece']:.3f} "
                f"answer p50 {statistics.median(times):.1f} ms p95 {np.percentile(times, 95):.1f} ms "
                f"(calibration {calibrate_s:.0f} s)",
                flush=True,
            )
        index.calibration = fitted
    finally:
        backend.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
