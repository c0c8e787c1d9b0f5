"""How the status thresholds trade localized answers on the stride split against confident
wrong answers on held-out walks.

Builds an ie-tower-dev map per protocol once (in process, default settings, the splits of
``wayfinder eval --sequence 3``, so the questions are the README tables'), and answers every
question once through ``services.localization.answer`` (the endpoint's code path) with
homography, query expansion and the graph test: with the current photo alone, and with the
sequence test over the question's photos. Each answer carries its confidence and its
``evidence.best_inliers``; the status under each pair of thresholds is then re-derived from
them with ``localizer.status_for``, the rule the endpoint uses: ``not_found`` stays ``not_found``,
and an answer is ``localized`` when its confidence reaches ``WAYFINDER_LOCALIZED_CONFIDENCE`` and its
best inliers reach ``WAYFINDER_LOCALIZED_MIN_INLIERS``. (At the settings the answers were made with, the
re-derived status must equal the answer's own; the bench stops if it does not.) Metrics come from
``app.evaluation.metrics.summarize``. Not a pass/fail test.

    python bench/status_rules.py [--dataset DIR] [--confidences 0.6,0.7,0.8] [--inliers 0,30,35,40]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration_sampling import read_dataset  # noqa: E402

SINGLE = ("homography", "query_expansion", "graph")
PROTOCOLS = ("stride", "heldout-walk")


def restated(body: dict, settings, localized_at: float, min_inliers: float) -> dict:
    """``body`` (a verified answer) with the status ``localizer.status_for`` gives it under
    the two thresholds; ``settings`` supply the others."""
    from app.services.localization import localizer_config
    from app.vision.localizer import status_for

    if body["status"] == "not_found":
        return body
    status = status_for(body["confidence"], True, body["evidence"]["best_inliers"],
                        localizer_config(settings).min_inliers, localized_at, settings.not_found_confidence,
                        min_inliers, settings.unverified_localized_confidence)
    return {**body, "status": status}


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ie-tower-dev")
    parser.add_argument("--confidences", default="0.5,0.6,0.7,0.8,0.9")
    parser.add_argument("--inliers", default="0,25,30,35,40,50")
    args = parser.parse_args()

    from app.evaluation.metrics import summarize
    from app.evaluation.runner import InProcess, to_answer
    from app.evaluation.protocols import PROTOCOLS as SPLITS
    from app.services.localization import answer

    graph_doc, rows, floor_of = read_dataset(args.dataset)
    bodies: dict[tuple[str, str], list[tuple[object, dict]]] = {}
    made_with = None  # the Settings the answers were made with
    for protocol in PROTOCOLS:
        split = SPLITS[protocol](rows, sequence=3)
        backend = InProcess(progress=False)
        try:
            backend.build(graph_doc, split.gallery, None)
            serving, settings = backend.serving, backend.settings
            made_with = settings
            print(f"{protocol}: {len(split.gallery)} mapped images, {len(split.questions)} questions", file=sys.stderr)
            for label, chosen, take in (("1 photo", SINGLE, 1), ("3 photos", SINGLE + ("sequence",), 3)):
                found = bodies.setdefault((protocol, label), [])
                for question in split.questions:
                    views = [backend._view(r) for r in question.rows[:take]]
                    found.append((question.current, answer(serving, backend.graph, settings, views, chosen)))
        finally:
            backend.close()

    assert made_with is not None
    for key, found in bodies.items():
        for _, body in found:
            if restated(body, made_with, made_with.localized_confidence,
                        made_with.localized_min_inliers)["status"] != body["status"]:
                raise SystemExit(f"{key}: the re-derived status differs from the answer's own; fix restated()")

    print(f"answers made with localized_confidence={made_with.localized_confidence}, "
          f"localized_min_inliers={made_with.localized_min_inliers}")
    header = ["confidence", "min inliers"] + [f"{p} {label}: {m}" for p in PROTOCOLS
                                              for label in ("1 photo", "3 photos")
                                              for m in ("localized", "precision", "loc&wrong")]
    print(" | ".join(header))
    for localized_at in _floats(args.confidences):
        for min_inliers in _floats(args.inliers):
            cells = [f"{localized_at:.2f}", f"{min_inliers:.0f}"]
            for protocol in PROTOCOLS:
                for label in ("1 photo", "3 photos"):
                    answers = [to_answer(row, restated(body, made_with, localized_at, min_inliers), floor_of)
                               for row, body in bodies[(protocol, label)]]
                    m = summarize(answers)["metrics"]
                    precision = m.get("precision_when_localized")  # absent when nothing is localized
                    cells += [f"{m['share_localized']:.1%}", "-" if precision is None else f"{precision:.1%}",
                              f"{m['wrong_localized_share']:.1%}"]
            print(" | ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
