"""How the confidence model's self-calibration samples trade the stride split against held-out walks.

Builds the ie-tower-dev maps of the stride and held-out-walk protocols once (in process, default
settings, the splits of ``wayfinder eval --sequence 3``), localizes every question once with
homography, query expansion and the graph test (the current photo alone, and its up to 3 photos
combined by the sequence test), then refits the confidence model with ``app.vision.calibration.self_calibrate``
under each variant below and re-decides every answer with it through
``services.localization.decide``, the endpoint's rule and thresholds (the evidence does not depend
on the calibration, so only the refit is repeated). Metrics come from
``app.evaluation.metrics.summarize``: per variant, protocol and photo count, the share localized,
the precision of ``localized``, localized-and-wrong, ECE (10 bins), the precision of answers with
confidence 0.9 or more, and place top-1. Not a pass/fail test.

    python bench/calibration_sampling.py [--dataset DIR] [--variants default,unseen10,...]

Variants: ``default`` (``CalibrationSampling()``: 600 samples, 200 sequences, 15 % hide their whole
walk). The others start from the defaults before this bench chose them (300 samples, 100 sequences,
each sample hides itself): ``unseen25`` (a quarter hide their whole walk, that default),
``unseen10``, ``unseen15``, ``unseen20``, ``unseen50`` (a tenth, 15 %, a fifth, half), ``nf2`` (a
quarter, and the others hide walk neighbours within 2 frames), ``s600`` (a quarter, 600 samples);
``unseen15_s600`` and ``unseen10_s600`` (600 samples and 200 sequences); ``unseen15_seed1`` and the
like draw the samples with another seed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

_BEFORE = {"samples": 300, "sequences": 100}
BASE_VARIANTS: dict[str, dict] = {
    "default": {},
    "unseen25": {**_BEFORE, "unseen_share": 0.25},
    "unseen10": {**_BEFORE, "unseen_share": 0.1},
    "unseen15": {**_BEFORE, "unseen_share": 0.15},
    "unseen20": {**_BEFORE, "unseen_share": 0.2},
    "unseen50": {**_BEFORE, "unseen_share": 0.5},
    "nf2": {**_BEFORE, "unseen_share": 0.25, "neighbour_frames": 2},
    "s600": {**_BEFORE, "unseen_share": 0.25, "samples": 600},
    "unseen15_s600": {"unseen_share": 0.15, "samples": 600, "sequences": 200},
    "unseen10_s600": {"unseen_share": 0.1, "samples": 600, "sequences": 200},
}
# Other draws of the same sampling (``unseen15_seed1``, ...): how much of a difference is the draw's.
VARIANTS: dict[str, dict] = {
    **BASE_VARIANTS,
    **{
        f"{name}_seed{seed}": {**BASE_VARIANTS[name], "seed": seed}
        for name in ("unseen15", "unseen25", "unseen15_s600", "unseen10_s600")
        for seed in (1, 2)
    },
}
SINGLE = ("homography", "query_expansion", "graph")
PHOTOS = ("1 photo", "3 photos")


def chosen_variants(parser: argparse.ArgumentParser, spec: str, variants: dict) -> list[str]:
    """The comma-separated names in ``spec``; a name not in ``variants`` is a usage error."""
    names = [n for n in spec.split(",") if n]
    unknown = [n for n in names if n not in variants]
    if unknown:
        parser.error(f"unknown variants {unknown}; choose from {', '.join(variants)}")
    return names


def read_dataset(folder: Path) -> tuple[dict, list, dict[str, int]]:
    """A dataset folder's graph document, manifest rows and floor of each tag."""
    from app.evaluation.manifest import read_manifest
    from app.evaluation.runner import _floors

    graph_doc = json.loads((folder / "graph.json").read_text())
    rows = read_manifest(folder / "manifest.csv")
    return graph_doc, rows, _floors(graph_doc, rows)


def ask_questions(backend, split, config, adjacent) -> dict[str, list[tuple]]:
    """Every question of ``split`` asked once of ``backend``'s map with homography, query
    expansion and the graph test: per photo count (``PHOTOS``), one ``(current row, the
    current view's result, evidence, tag)`` a question."""
    from app.vision import localizer, sequence

    index = backend.serving.map_index
    asked: dict[str, list[tuple]] = {label: [] for label in PHOTOS}
    for question in split.questions:
        results = [
            localizer.localize_view(index, backend._view(r).query, SINGLE, config, adjacent) for r in question.rows[:3]
        ]
        current = results[0]
        # As the endpoint does, the sequence test applies only when there are several views.
        combined = sequence.combine_sequence(results, adjacent) if len(results) > 1 else current
        asked["1 photo"].append((question.current, current, current.evidence, current.tag))
        asked["3 photos"].append((question.current, current, combined.evidence, combined.tag))
    return asked


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dataset", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ie-tower-dev"
    )
    parser.add_argument("--variants", default=",".join(VARIANTS))
    args = parser.parse_args()
    names = chosen_variants(parser, args.variants, VARIANTS)

    from app.evaluation.metrics import summarize
    from app.evaluation.protocols import PROTOCOLS
    from app.evaluation.runner import InProcess, to_answer
    from app.services.localization import _candidates, adjacency, decide, localizer_config
    from app.vision.calibration import CalibrationSampling, self_calibrate

    graph_doc, rows, floor_of = read_dataset(args.dataset)
    lines: dict[str, list[str]] = {name: [] for name in names}
    for protocol in ("stride", "heldout-walk"):
        split = PROTOCOLS[protocol](rows, sequence=3)
        backend = InProcess(progress=False)
        try:
            backend.build(graph_doc, split.gallery, None)
            index, graph, settings = backend.serving.map_index, backend.graph, backend.settings
            config, adjacent = localizer_config(settings), adjacency(graph)
            asked = ask_questions(backend, split, config, adjacent)
            for name in names:
                started = time.perf_counter()
                calibration = self_calibrate(index, adjacent, config, CalibrationSampling(**VARIANTS[name]))
                print(f"{protocol}: {name} fitted in {time.perf_counter() - started:.0f} s", file=sys.stderr)
                for label in PHOTOS:
                    answers = []
                    for row, current, evidence, tag in asked[label]:
                        status, p = decide(config, evidence, current.verified, tag, calibration)
                        body = {
                            "status": status,
                            "tag": tag,
                            "confidence": p,
                            "candidates": _candidates(graph, current.place_scores, tag),
                            "matches": [{"tag": m.tag} for m in current.matches[:10]],
                        }
                        answers.append(to_answer(row, body, floor_of))
                    summary = summarize(answers)
                    m, confident = summary["metrics"], summary["calibration"]["confident"]
                    precision = m.get("precision_when_localized")  # absent when nothing is localized
                    sure = confident["precision"]
                    lines[name].append(
                        f"{protocol} {label}: localized {m['share_localized']:.1%} "
                        f"precision {'-' if precision is None else f'{precision:.1%}'} "
                        f"localized&wrong {m['wrong_localized_share']:.1%} ECE {m['ece']:.3f} "
                        f"conf>=0.9 {confident['count']} ({'-' if sure is None else f'{sure:.1%}'} right) "
                        f"top-1 {m['place_top1']:.1%}"
                    )
        finally:
            backend.close()
    for name in names:
        print(f"{name}: " + " | ".join(lines[name]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
