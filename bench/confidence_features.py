"""Whether the map's look-alikes, read by the confidence model, make held-out walks' confidence honest.

The per-place inlier floor (``app.vision.status.localized_floor``) moves the status of an answer
whose inliers are no more than another place's views drew for its place; the confidence
model does not see it. This bench builds the ie-tower-dev maps of the stride and held-out-walk
protocols (in process, default settings, the splits of ``wayfinder eval --sequence 3``),
asks every question once with homography, query expansion and the graph test (alone, and
with the sequence test over the question's up to 3 photos; ``calibration_sampling.ask_questions``),
and keeps the self-calibration samples the verified model was fitted on
(``app.vision.calibration.calibration_samples``, the training's own draw). It then refits
that model with each variant's extra features appended to ``reliability_features``' rows, and
re-decides every verified answer:

- ``none``: the fitted features only (it must give the map's own confidences; the bench
  stops if it does not);
- ``margin``: log(1 + best inliers) - log(1 + the place's floor); ``margin_below``: the
  same, 0 at or over the floor;
- ``below``: 1 under the floor, else 0;
- ``exceedance``: the share of the place's look-alikes with as many inliers or more,
  (count + 0.5) / (look-alikes + 1);
- ``look_alike_level``: log(1 + the 75th percentile of the place's look-alikes);
- ``own_median``, ``own_p25``: log(1 + best inliers) less the median (or the 25th
  percentile) of log(1 + best inliers) over the place's right single-photo self-calibration
  samples (a place with fewer than two: the median of the places' levels). A view of
  another floor's identical wing shares the architecture but not the posters and scuffs,
  so it may draw fewer inliers than the place's own new photos do. The training does not
  record these levels; the bench derives them from the samples the training drew, the
  sample itself included.

``--caps`` adds, for each variant, a cap on the confidence of answers under their floor:
``none``, ``fitted`` (the share of the self-calibration samples under their floor that were
right), or a number. The status follows ``app.vision.status.status_for`` with the server's
thresholds, and metrics come from ``app.evaluation.metrics.summarize``. Unverified answers
keep the map's own model. Not a pass/fail test.

``--cache DIR`` keeps each protocol's answers and samples in a pickle there (building and
asking took about 8 min a protocol on two cores), so later runs refit in seconds. The pickle
records the settings it was made with; a run with other settings stops rather than reuse it.

    python bench/confidence_features.py [--dataset DIR] [--cache DIR] [--variants none,margin,...]
        [--caps none,fitted,0.4]
"""

from __future__ import annotations

import argparse
import pickle
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration_sampling import PHOTOS, ask_questions, chosen_variants, read_dataset  # noqa: E402

from app.vision.localizer import PRESETS  # noqa: E402

#: The status thresholds the server answers with.
STATUS = PRESETS["default"].status

PROTOCOLS = ("stride", "heldout-walk")
VARIANTS = ("none", "margin", "margin_below", "below", "exceedance", "look_alike_level", "own_median", "own_p25")
OWN_LEVELS = {"own_median": 50.0, "own_p25": 25.0}


def place_floor(settings, calibration: dict, tag: str) -> float:
    """The inlier floor ``decide`` applies to an answer naming ``tag``."""
    from app.vision.status import localized_floor

    return localized_floor(
        calibration, tag, STATUS.localized_min_inliers, STATUS.look_alike_percentile, STATUS.unprobed_min_inliers
    )


def extra_features(variant: str, best_inliers: float, tag: str, calibration: dict, settings) -> list[float]:
    """The variant's features beyond ``confidence.FEATURE_NAMES`` for one answer."""
    if variant == "none":
        return []
    floor = place_floor(settings, calibration, tag)
    counts = np.asarray((calibration.get("look_alikes") or {}).get(tag) or [], np.float64)
    if variant == "margin":
        return [float(np.log1p(best_inliers) - np.log1p(floor))]
    if variant == "margin_below":
        return [float(min(0.0, np.log1p(best_inliers) - np.log1p(floor)))]
    if variant == "below":
        return [float(best_inliers < floor)]
    if variant == "exceedance":
        return [(float((counts >= best_inliers).sum()) + 0.5) / (counts.size + 1.0)]
    if variant == "look_alike_level":
        return [float(np.log1p(np.percentile(counts, 75))) if counts.size else 0.0]
    if variant in OWN_LEVELS:
        levels = calibration["own_levels"][variant]
        return [float(np.log1p(best_inliers) - levels["places"].get(tag, levels["default"]))]
    raise ValueError(variant)


def own_levels(samples: list) -> dict[str, dict]:
    """Per ``OWN_LEVELS`` variant: each place's level of log(1 + best inliers) over its right
    single-photo samples (places with two or more), and the median of those levels."""
    by_place: dict[str, list[float]] = {}
    for evidence, tag, right in samples:
        if right and evidence.views == 1:
            by_place.setdefault(tag, []).append(float(np.log1p(evidence.best_inliers)))
    out = {}
    for variant, percentile in OWN_LEVELS.items():
        places = {tag: float(np.percentile(values, percentile)) for tag, values in by_place.items() if len(values) >= 2}
        out[variant] = {"places": places, "default": float(np.median(list(places.values()))) if places else 0.0}
    return out


def refit(samples: list, calibration: dict, settings, variant: str) -> dict:
    """The verified model refitted on ``samples`` with the variant's features appended."""
    from app.vision import confidence
    from app.vision.calibration import reliability_features

    rows, reliability = reliability_features(samples)
    extra = [extra_features(variant, evidence.best_inliers, tag, calibration, settings) for evidence, tag, _ in samples]
    model = confidence.fit(
        np.hstack([rows, np.asarray(extra, np.float64).reshape(len(samples), -1)]),
        np.array([ok for _, _, ok in samples]),
    )
    if model:
        model["place_reliability"] = reliability
    return model


def confidence_of(model: dict, evidence, tag: str, calibration: dict, settings, variant: str) -> float:
    from app.vision import confidence

    reliability = model["place_reliability"].get(tag, model["positive_rate"])
    x = np.concatenate(
        [
            confidence.feature_vector(replace(evidence, place_reliability=reliability)),
            extra_features(variant, evidence.best_inliers, tag, calibration, settings),
        ]
    )
    return float(confidence.predict(model, x)[0])


def collect(protocol: str, graph_doc: dict, rows: list) -> dict:
    """Build the protocol's map, ask its questions and keep what the refits need."""
    from app.evaluation.protocols import PROTOCOLS as SPLITS
    from app.evaluation.runner import InProcess
    from app.services.localization import _candidates, adjacency, localizer_config
    from app.vision.calibration import CalibrationSampling, calibration_samples, fit_with_reliability

    split = SPLITS[protocol](rows, sequence=3)
    backend = InProcess(progress=False)
    try:
        backend.build(graph_doc, split.gallery, None)
        index, graph = backend.serving.map_index, backend.graph
        config, adjacent = localizer_config(backend.settings), adjacency(graph)
        asked = ask_questions(backend, split, config, adjacent)
        samples, _ = calibration_samples(index, adjacent, config, CalibrationSampling())
        if fit_with_reliability(samples) != index.calibration.get("verified"):
            raise SystemExit(f"{protocol}: the refitted calibration differs from the training's")
        answers = {
            label: [
                (
                    row,
                    current.verified,
                    evidence,
                    tag,
                    _candidates(graph, current.place_scores, tag),
                    [{"tag": m.tag} for m in current.matches[:10]],
                )
                for row, current, evidence, tag in found
            ]
            for label, found in asked.items()
        }
        return {"answers": answers, "samples": samples, "calibration": index.calibration}
    finally:
        backend.close()


def report(data: dict, floor_of: dict[str, int], settings, variant: str, models: dict[str, dict], cap: str) -> str:
    """One line: per protocol and photo count, the figures under ``variant`` (whose refitted
    model of each protocol is ``models[protocol]``) and ``cap``."""
    from app.evaluation.metrics import summarize
    from app.evaluation.runner import to_answer
    from app.services.localization import decide, localizer_config
    from app.vision.status import status_for

    config = localizer_config(settings)
    parts = []
    for protocol, found in data.items():
        calibration, samples = found["calibration"], found["samples"]
        model = models[protocol]
        under = [
            right
            for evidence, tag, right in samples
            if config.min_inliers <= evidence.best_inliers < place_floor(settings, calibration, tag)
        ]
        if cap == "fitted":
            ceiling = float(np.mean(under)) if under else None  # nothing under a floor: nothing to cap
        else:
            ceiling = None if cap == "none" else float(cap)
        if cap != "none":
            parts.append(f"{protocol} cap {'-' if ceiling is None else f'{ceiling:.3f}'}")
        for label in PHOTOS:
            answers = []
            for row, verified, evidence, tag, candidates, matches in found["answers"][label]:
                status, p = decide(config, evidence, verified, tag, calibration)
                if verified and tag is not None:
                    mine = confidence_of(model, evidence, tag, calibration, settings, variant)
                    if variant == "none" and abs(mine - p) > 1e-9:
                        raise SystemExit(f"{protocol}: variant none gives {mine}, the map {p}")
                    floor = place_floor(settings, calibration, tag)
                    if ceiling is not None and evidence.best_inliers < floor:
                        mine = min(mine, ceiling)
                    p = mine
                    status = status_for(
                        p,
                        True,
                        evidence.best_inliers,
                        config.min_inliers,
                        STATUS.localized_confidence,
                        STATUS.not_found_confidence,
                        floor,
                        STATUS.unverified_localized_confidence,
                    )
                body = {"status": status, "tag": tag, "confidence": p, "candidates": candidates, "matches": matches}
                answers.append(to_answer(row, body, floor_of))
            summary = summarize(answers)
            m, sure = summary["metrics"], summary["calibration"]["confident"]
            precision, sure_right = m.get("precision_when_localized"), sure["precision"]
            parts.append(
                f"{protocol} {label}: localized {m['share_localized']:.1%} "
                f"({'-' if precision is None else f'{precision:.1%}'}) wrong {m['wrong_localized_share']:.1%} "
                f"ECE {m['ece']:.3f} conf>=0.9 {sure['count']} "
                f"({'-' if sure_right is None else f'{sure_right:.0%}'} right)"
            )
    return f"{variant} / cap {cap}: " + " | ".join(parts)


def look_alike_band(data: dict, low: int = 20, high: int = 48) -> str:
    """Single-photo answers with ``low`` to ``high - 1`` inliers and a vote share of 0.9 or
    more (what the confident wrong held-out answers look like): per protocol, how many,
    how many right, and the place named most; and the share of the self-calibration
    samples in the same band that were right."""
    parts = []
    for protocol, found in data.items():
        named: dict[str, list[bool]] = {}
        for row, verified, evidence, tag, _, _ in found["answers"][PHOTOS[0]]:
            if verified and tag is not None and low <= evidence.best_inliers < high and evidence.vote_share >= 0.9:
                named.setdefault(tag, []).append(tag in row.accepted)
        answers = [right for rights in named.values() for right in rights]
        top = max(named.items(), key=lambda kv: len(kv[1]), default=None)
        band = [
            right
            for evidence, _, right in found["samples"]
            if low <= evidence.best_inliers < high and evidence.vote_share >= 0.9
        ]
        parts.append(
            f"{protocol}: {sum(answers)} of {len(answers)} right"
            + (f", {len(top[1])} naming {top[0]} ({sum(top[1])} right)" if top else "")
            + f"; self-calibration samples {sum(band)} of {len(band)} right"
        )
    return f"1 photo, {low}-{high - 1} inliers, vote share >= 0.9: " + " | ".join(parts)


def under_floor(data: dict, settings) -> str:
    """Per protocol and photo count: the verified answers with at least ``min_inliers`` but
    fewer than their place's floor, and how many of them are right."""
    from app.services.localization import localizer_config

    min_inliers = localizer_config(settings).min_inliers
    parts = []
    for protocol, found in data.items():
        for label in PHOTOS:
            rights = [
                tag in row.accepted
                for row, verified, evidence, tag, _, _ in found["answers"][label]
                if verified
                and tag is not None
                and min_inliers <= evidence.best_inliers < place_floor(settings, found["calibration"], tag)
            ]
            parts.append(f"{protocol} {label}: {sum(rights)} of {len(rights)} right")
    return "under their place's floor: " + " | ".join(parts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dataset", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ie-tower-dev"
    )
    parser.add_argument("--cache", type=Path, help="keep (and reuse) each protocol's answers here")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--caps", default="none", help="comma-separated: none, fitted or a number in 0..1")
    args = parser.parse_args()
    variants = chosen_variants(parser, args.variants, dict.fromkeys(VARIANTS))
    caps = [c for c in args.caps.split(",") if c]
    for cap in caps:
        if cap in ("none", "fitted"):
            continue
        try:
            valid = 0.0 <= float(cap) <= 1.0
        except ValueError:
            valid = False
        if not valid:
            parser.error(f"a cap is none, fitted or a number in 0..1, not {cap!r}")

    from app.config import Settings

    settings = Settings()
    made_with = settings.model_dump(mode="json", exclude={"database_url", "admin_token", "client_token"})
    graph_doc, rows, floor_of = read_dataset(args.dataset)
    data = {}
    for protocol in PROTOCOLS:
        path = args.cache / f"{protocol}.pickle" if args.cache else None
        if path is not None and path.exists():
            data[protocol] = pickle.loads(path.read_bytes())
            if data[protocol].get("settings") != made_with:
                raise SystemExit(f"{path} was made with other settings; delete it to rebuild")
            continue
        data[protocol] = {**collect(protocol, graph_doc, rows), "settings": made_with}
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(pickle.dumps(data[protocol]))
    for found in data.values():
        found["calibration"] = {**found["calibration"], "own_levels": own_levels(found["samples"])}
    print(look_alike_band(data), flush=True)
    print(under_floor(data, settings), flush=True)
    # A variant's model does not depend on the cap: fitted once, reported under every cap.
    models = {
        variant: {
            protocol: refit(found["samples"], found["calibration"], settings, variant)
            for protocol, found in data.items()
        }
        for variant in variants
    }
    for cap in caps:
        for variant in variants:
            print(report(data, floor_of, settings, variant, models[variant], cap), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
