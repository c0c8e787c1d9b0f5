"""How the status thresholds trade localized answers on the stride split against confident
wrong answers on held-out walks.

Builds an ie-tower-dev map per protocol once (in process, default settings, the splits of
``wayfinder eval --sequence 3``, so the questions are the README tables'), and answers every
question once through ``services.localization.answer`` (the endpoint's code path) with
homography, query expansion and the graph test: with the current photo alone, and with the
sequence test over the question's photos. Each answer carries its confidence and its
``evidence.best_inliers``; the status under each triple of thresholds is then re-derived from
them with ``status.status_for``, the rule the endpoint uses: ``not_found`` stays ``not_found``,
and an answer is ``localized`` when its confidence reaches ``StatusConfig.localized_confidence`` and its
best inliers reach its place's floor, ``status.localized_floor`` of the map's calibration with
``localized_min_inliers`` and ``look_alike_percentile``. (At the settings the
answers were made with, the re-derived status must equal the answer's own; the bench stops if it
does not.) Metrics come from ``app.evaluation.metrics.summarize``. Not a pass/fail test.

``--folds`` checks the choice itself, which the grid makes on the same questions it reports.
The questions are split by the parity of their floor (both protocols). On each half the
bench picks the grid's setting with the most stride questions localized (1 photo plus 3
photos) among those whose stride precision is at least 97 % and whose held-out "localized
and wrong" share is at most 3 %, with 1 and with 3 photos (the issue's bounds). It then
reports that setting, and the server's defaults, on the other half.

    python bench/status_rules.py [--dataset DIR] [--confidences 0.6,0.7,0.8] [--inliers 0,30,35,40]
        [--percentiles 50,75,90] [--folds]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration_sampling import read_dataset  # noqa: E402

from app.vision.localizer import PRESETS  # noqa: E402

#: The status thresholds the server answers with.
STATUS = PRESETS["default"].status

SINGLE = ("homography", "query_expansion", "graph")
PROTOCOLS = ("stride", "heldout-walk")
LABELS = ("1 photo", "3 photos")
MIN_PRECISION = 0.97  # the bounds, which --folds chooses under
MAX_WRONG_LOCALIZED = 0.03


Setting = tuple[float, float, float]  # confidence, min inliers, look-alike percentile


def restated(body: dict, settings, calibration: dict, setting: Setting) -> dict:
    """``body`` (a verified answer of the map calibrated with ``calibration``) with the status
    ``status.status_for`` gives it under ``setting``; ``settings`` supply the others."""
    from app.services.localization import localizer_config
    from app.vision.status import localized_floor, status_for

    if body["status"] == "not_found":
        return body
    localized_at, min_inliers, percentile = setting
    floor = localized_floor(calibration, body["tag"], min_inliers, percentile, STATUS.unprobed_min_inliers)
    status = status_for(
        body["confidence"],
        True,
        body["evidence"]["best_inliers"],
        localizer_config(settings).min_inliers,
        localized_at,
        STATUS.not_found_confidence,
        floor,
        STATUS.unverified_localized_confidence,
    )
    return {**body, "status": status}


def grid_metrics(
    bodies: dict,
    settings,
    calibrations: dict[str, dict],
    floor_of: dict[str, int],
    setting: Setting,
    floors: set[int] | None = None,
) -> dict[tuple[str, str], dict]:
    """``summarize`` metrics per (protocol, photos) under ``setting``, over the questions
    whose place is on one of ``floors`` (all questions when None)."""
    from app.evaluation.metrics import summarize
    from app.evaluation.runner import to_answer

    out = {}
    for key, found in bodies.items():
        calibration = calibrations[key[0]]
        answers = [
            to_answer(row, restated(body, settings, calibration, setting), floor_of)
            for row, body in found
            if floors is None or floor_of.get(row.tag) in floors
        ]
        out[key] = summarize(answers)["metrics"]
    return out


def admissible(metrics: dict[tuple[str, str], dict]) -> bool:
    """Within the issue's bounds: stride precision and held-out confident wrong answers."""
    for label in LABELS:
        precision = metrics[("stride", label)].get("precision_when_localized")
        if precision is None or precision < MIN_PRECISION:
            return False
        if metrics[("heldout-walk", label)]["wrong_localized_share"] > MAX_WRONG_LOCALIZED:
            return False
    return True


def _row_cells(metrics: dict[tuple[str, str], dict]) -> list[str]:
    cells = []
    for protocol in PROTOCOLS:
        for label in LABELS:
            m = metrics[(protocol, label)]
            precision = m.get("precision_when_localized")  # absent when nothing is localized
            cells += [
                f"{m['share_localized']:.1%}",
                "-" if precision is None else f"{precision:.1%}",
                f"{m['wrong_localized_share']:.1%}",
            ]
    return cells


def _label(setting: Setting) -> list[str]:
    return [f"{setting[0]:.2f}", f"{setting[1]:.0f}", f"{setting[2]:.0f}"]


def folds(bodies: dict, settings, calibrations: dict[str, dict], floor_of: dict[str, int], grid: list[Setting]) -> None:
    """Choose on the floors of one parity, report on the other (see the module docstring)."""
    all_floors = {f for found in bodies.values() for row, _ in found if (f := floor_of.get(row.tag)) is not None}
    halves = {"even floors": {f for f in all_floors if f % 2 == 0}, "odd floors": {f for f in all_floors if f % 2}}
    defaults = _defaults(settings)
    for fit_name, fit_floors in halves.items():
        test_name, test_floors = next((n, f) for n, f in halves.items() if n != fit_name)
        scored = []
        for setting in grid:
            m = grid_metrics(bodies, settings, calibrations, floor_of, setting, floors=fit_floors)
            if admissible(m):
                scored.append((sum(m[("stride", label)]["share_localized"] for label in LABELS), setting))
        if not scored:
            print(f"chosen on {fit_name}: no setting of the grid is within the bounds")
            continue
        chosen = max(scored)[1]
        sizes = ", ".join(
            f"{sum(1 for row, _ in bodies[(p, LABELS[0])] if floor_of.get(row.tag) in test_floors)} {p}"
            for p in PROTOCOLS
        )
        print(
            f"chosen on {fit_name}: confidence {chosen[0]:.2f}, min inliers {chosen[1]:.0f}, "
            f"look-alike percentile {chosen[2]:.0f}; on {test_name} ({sizes} questions):"
        )
        for name, setting in (("chosen", chosen), ("defaults", defaults)):
            m = grid_metrics(bodies, settings, calibrations, floor_of, setting, floors=test_floors)
            print(
                " | ".join(
                    [f"  {name}"]
                    + _label(setting)
                    + _row_cells(m)
                    + ["within bounds" if admissible(m) else "outside bounds"]
                ),
                flush=True,
            )


def _defaults(settings) -> Setting:
    return (STATUS.localized_confidence, float(STATUS.localized_min_inliers), STATUS.look_alike_percentile)


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dataset", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ie-tower-dev"
    )
    parser.add_argument("--confidences", default="0.5,0.6,0.7,0.8,0.9")
    parser.add_argument("--inliers", default="0,25,30,35,40,50")
    parser.add_argument(
        "--percentiles",
        default="50,75,90",
        help="look-alike percentiles of the per-place floors (status.localized_floor)",
    )
    parser.add_argument(
        "--folds",
        action="store_true",
        help="choose the thresholds on half the floors and report them on the other half",
    )
    args = parser.parse_args()

    from app.evaluation.protocols import PROTOCOLS as SPLITS
    from app.evaluation.runner import InProcess
    from app.services.localization import answer

    graph_doc, rows, floor_of = read_dataset(args.dataset)
    bodies: dict[tuple[str, str], list[tuple[object, dict]]] = {}
    calibrations: dict[str, dict] = {}
    made_with = None  # the Settings the answers were made with
    for protocol in PROTOCOLS:
        split = SPLITS[protocol](rows, sequence=3)
        backend = InProcess(progress=False)
        try:
            backend.build(graph_doc, split.gallery, None)
            serving, settings = backend.serving, backend.settings
            made_with = settings
            calibrations[protocol] = serving.map_index.calibration
            print(f"{protocol}: {len(split.gallery)} mapped images, {len(split.questions)} questions", file=sys.stderr)
            for label, chosen, take in zip(LABELS, (SINGLE, SINGLE + ("sequence",)), (1, 3)):
                found = bodies.setdefault((protocol, label), [])
                for question in split.questions:
                    views = [backend._view(r) for r in question.rows[:take]]
                    found.append((question.current, answer(serving, backend.graph, settings, views, chosen)))
        finally:
            backend.close()

    assert made_with is not None
    for key, found in bodies.items():
        for _, body in found:
            if restated(body, made_with, calibrations[key[0]], _defaults(made_with))["status"] != body["status"]:
                raise SystemExit(f"{key}: the re-derived status differs from the answer's own; fix restated()")

    print(
        f"answers made with localized_confidence={STATUS.localized_confidence}, "
        f"localized_min_inliers={STATUS.localized_min_inliers}, "
        f"look_alike_percentile={STATUS.look_alike_percentile}"
    )
    header = ["confidence", "min inliers", "percentile"] + [
        f"{p} {label}: {m}" for p in PROTOCOLS for label in LABELS for m in ("localized", "precision", "loc&wrong")
    ]
    print(" | ".join(header))
    grid = [
        (c, i, q) for c in _floats(args.confidences) for i in _floats(args.inliers) for q in _floats(args.percentiles)
    ]
    for setting in grid:
        metrics = grid_metrics(bodies, made_with, calibrations, floor_of, setting)
        print(" | ".join(_label(setting) + _row_cells(metrics)), flush=True)
    if args.folds:
        folds(bodies, made_with, calibrations, floor_of, grid)
    return 0


if __name__ == "__main__":
    sys.exit(main())
