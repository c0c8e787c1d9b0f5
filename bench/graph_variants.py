"""How the physical-graph test's voting choices move accuracy on the stride split and held-out walks.

Builds an ie-tower-dev map per protocol once (in process, default settings, the splits of
``wayfinder eval --sequence 3``, so the questions are the README tables'). Then for each variant
below it refits the confidence model on the map with that variant (``calibration.self_calibrate``,
as training does) and answers every question through ``services.localization.answer`` (the
endpoint's code path) with homography, query expansion and the graph test, once with the
current photo alone and once with the sequence test over all of the question's photos. Metrics
come from ``app.evaluation.metrics.summarize``, as in ``wayfinder eval``. Not a pass/fail test.

    python bench/graph_variants.py [--dataset DIR] [--protocols stride,heldout-walk] [--variants a,b]

Variants: ``votes`` (the defaults before this bench: the place with the most supported votes,
inliers squared times similarity, adjacent places adding a quarter of theirs), ``best_image`` (the
graph test still rejects minority tags, then the best verified image among the kept tags answers),
``ns0_ip3`` (votes, no neighbour support, inliers cubed), ``best_image_ip3``, ``best_image_ns0``,
and ``default`` (the current defaults: best image, no neighbour support, inliers cubed).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration_sampling import chosen_variants, read_dataset  # noqa: E402

VARIANTS: dict[str, dict] = {
    "votes": {"graph_winner": "votes", "inlier_power": 2.0, "neighbour_support": 0.25},
    "best_image": {"graph_winner": "best_image", "inlier_power": 2.0, "neighbour_support": 0.25},
    "ns0_ip3": {"graph_winner": "votes", "inlier_power": 3.0, "neighbour_support": 0.0},
    "best_image_ip3": {"graph_winner": "best_image", "inlier_power": 3.0, "neighbour_support": 0.25},
    "best_image_ns0": {"graph_winner": "best_image", "inlier_power": 2.0, "neighbour_support": 0.0},
    "default": {},
}
SINGLE = ("homography", "query_expansion", "graph")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dataset", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ie-tower-dev"
    )
    parser.add_argument("--protocols", default="stride,heldout-walk")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names of VARIANTS")
    args = parser.parse_args()
    names = chosen_variants(parser, args.variants, VARIANTS)

    from app.evaluation.metrics import summarize
    from app.evaluation.protocols import PROTOCOLS
    from app.evaluation.runner import InProcess, to_answer
    from app.services.localization import adjacency, answer, localizer_config
    from app.vision import calibration

    graph_doc, rows, floor_of = read_dataset(args.dataset)
    for protocol in [p for p in args.protocols.split(",") if p]:
        split = PROTOCOLS[protocol](rows, sequence=3)
        backend = InProcess(progress=False)
        try:
            backend.build(graph_doc, split.gallery, None)
            serving, settings = backend.serving, backend.settings
            adjacent = adjacency(backend.graph)
            views = {r.path: backend._view(r) for q in split.questions for r in q.rows}
            print(f"{protocol}: {len(split.gallery)} mapped images, {len(split.questions)} questions", file=sys.stderr)
            fitted = serving.map_index.calibration
            for name in names:
                config = dataclasses.replace(localizer_config(settings), **VARIANTS[name])
                serving.map_index.calibration = calibration.self_calibrate(serving.map_index, adjacent, config)
                for label, chosen, take in (("1 photo", SINGLE, 1), ("3 photos", SINGLE + ("sequence",), 3)):
                    answers = []
                    for question in split.questions:
                        body = answer(
                            serving,
                            backend.graph,
                            settings,
                            [views[r.path] for r in question.rows[:take]],
                            chosen,
                            config=config,
                        )
                        answers.append(to_answer(question.current, body, floor_of))
                    m = summarize(answers)["metrics"]
                    print(
                        f"{protocol:12s} {name:15s} {label:8s} place top-1 {m['place_top1']:.1%} "
                        f"floor top-1 {m['floor_top1']:.1%} localized {m['share_localized']:.1%} "
                        f"precision {m['precision_when_localized']:.1%} "
                        f"localized&wrong {m['wrong_localized_share']:.1%} ECE {m['ece']:.3f}",
                        flush=True,
                    )
            serving.map_index.calibration = fitted
        finally:
            backend.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
