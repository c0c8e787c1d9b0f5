"""How the confidence model's self-calibration samples trade the stride split against held-out walks.

Builds the ie-tower-dev maps of the stride and held-out-walk protocols once (in process, default
settings), localizes every single-photo question with homography, query expansion and the graph
test, then refits the confidence model with ``localizer.self_calibrate`` under each variant below
and re-decides every answer with it (the evidence does not depend on the calibration, so only the
refit is repeated). Prints, per variant and protocol: the share localized, the precision of
``localized``, localized-and-wrong, ECE (10 bins) and place top-1. Not a pass/fail test.

    python bench/calibration_sampling.py [--dataset DIR]

Variants: ``current`` (the defaults: each sample hides only itself, a quarter hide their whole
walk), ``nf2`` (hide walk neighbours within 2 frames), ``unseen50`` (half hide their whole walk),
``nf2_unseen50``, ``s600`` (600 samples instead of 300), ``unseen10`` (a tenth hide their walk).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

VARIANTS: dict[str, dict] = {
    "current": {},
    "nf2": {"neighbour_frames": 2},
    "unseen50": {"unseen_share": 0.5},
    "nf2_unseen50": {"neighbour_frames": 2, "unseen_share": 0.5},
    "s600": {"samples": 600},
    "unseen10": {"unseen_share": 0.1},
}


def expected_calibration_error(confidence: np.ndarray, right: np.ndarray, bins: int = 10) -> float:
    """ECE over ``bins`` equal-width confidence bins (the last one closed), as in the eval report."""
    total = 0.0
    for b in range(bins):
        upper = (confidence < (b + 1) / bins) if b < bins - 1 else (confidence <= 1.0)
        chosen = (confidence >= b / bins) & upper
        if chosen.any():
            total += chosen.mean() * abs(confidence[chosen].mean() - right[chosen].mean())
    return total


def right_answer(tag: str | None, row) -> bool:
    """Whether ``tag`` answers the question whose current frame is manifest ``row``."""
    return tag is not None and (tag == row.tag or tag in row.accepted)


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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ie-tower-dev")
    args = parser.parse_args()

    from app.evaluation.protocols import PROTOCOLS
    from app.evaluation.runner import InProcess
    from app.services.localization import adjacency, decide, localizer_config
    from app.vision import localizer

    graph_doc, rows, _ = read_dataset(args.dataset)
    results: dict[str, tuple[list, dict, tuple]] = {}
    for protocol in ("stride", "heldout-walk"):
        split = PROTOCOLS[protocol](rows, sequence=1)
        backend = InProcess(progress=False)
        try:
            backend.build(graph_doc, split.gallery, None)
            index = backend.serving.map_index
            config, adjacent = localizer_config(backend.settings), adjacency(backend.graph)
            answers = []
            for question in split.questions:
                view = backend._view(question.current)
                result = localizer.localize_view(index, view.query, ("homography", "query_expansion", "graph"),
                                                 config, adjacent)
                answers.append((result.evidence, result.tag, right_answer(result.tag, question.current)))
            calibrations = {}
            for name, options in VARIANTS.items():
                started = time.perf_counter()
                calibrations[name] = localizer.self_calibrate(index, adjacent, config, **options)
                print(f"{protocol}: {name} fitted in {time.perf_counter() - started:.0f} s", file=sys.stderr)
            results[protocol] = (answers, calibrations, (backend.settings, config))
        finally:
            backend.close()
    for name in VARIANTS:
        line = [f"{name:13s}"]
        for protocol, (answers, calibrations, (settings, config)) in results.items():
            confidences, right, localized = [], [], []
            for evidence, tag, correct in answers:
                status, p = decide(settings, config, evidence, True, tag, calibrations[name])
                confidences.append(p if tag is not None else 0.0)
                right.append(correct)
                localized.append(status == "localized")
            c, y, loc = np.array(confidences), np.array(right), np.array(localized)
            precision = y[loc].mean() if loc.any() else 0.0
            line.append(f"{protocol}: localized {loc.mean():.1%} precision {precision:.1%} "
                        f"localized&wrong {(loc & ~y).mean():.1%} ECE {expected_calibration_error(c, y):.3f} "
                        f"top-1 {y.mean():.1%}")
        print(" | ".join(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
