"""Write an evaluation run to disk: ``report.json``, ``summary.md`` and three PNG plots.

``report.json`` has a top-level ``metrics`` object (the keys of ``metrics.METRIC_KEYS`` that
apply), an optional ``ablation`` list of ``{tests, metrics}`` with the baseline first, ``meta``
(how the run was made), ``confusions``, ``calibration`` and, for the reader's convenience,
``status_shares``, ``latency_ms`` (per stage), ``pr_curve``, ``counts`` and ``distractors``.

``markdown_table`` is the one table renderer, also used for the README's results table and for
the coverage report's text (``format_coverage_report``, ``wayfinder coverage``).
Fractions are shown as percentages with one decimal, ``pr_auc`` and ``ece`` with three
decimals, latencies in whole milliseconds, and a missing value as an en dash.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from app.evaluation.metrics import METRIC_KEYS, Answer, summarize
from app.evaluation.plots import plot_confusion, plot_pr, plot_reliability

__all__ = [
    "write_report",
    "markdown_table",
    "format_coverage_report",
    "format_value",
    "ablation_rows",
    "LABELS",
    "FILES",
]

FILES = {
    "json": "report.json",
    "summary": "summary.md",
    "pr": "pr_curve.png",
    "reliability": "reliability.png",
    "confusion": "confusion.png",
}

LABELS = {
    "tests": "tests",
    "place_top1": "place top-1 %",
    "place_top5": "place top-5 %",
    "floor_top1": "floor top-1 %",
    "recall_at_1": "R@1 %",
    "recall_at_5": "R@5 %",
    "recall_at_10": "R@10 %",
    "precision_when_localized": "precision localized %",
    "share_localized": "localized %",
    "wrong_localized_share": "localized & wrong %",
    "pr_auc": "PR AUC",
    "ece": "ECE",
    "latency_ms_p50": "latency p50 ms",
    "latency_ms_p95": "latency p95 ms",
    "localized": "localized %",
    "uncertain": "uncertain %",
    "not_found": "not found %",
    "share_not_found": "not found %",
    "share_uncertain": "uncertain %",
    "share_localized_distractor": "localized %",
    "answers": "answers",
    "share_at_90": "confidence >= 0.9 %",
    "precision_at_90": "precision at >= 0.9 %",
    "share_noticed_within": "off route noticed within 2 %",
    "false_alarm_share": "false alarms %",
    "wrong_arrivals": "wrong arrivals",
}

BASELINE = "baseline (ranking + majority vote)"
_PLAIN = {"pr_auc", "ece"}
_PERCENT = {"precision_at_90"}
MISSING = "\u2013"


def format_value(key: str, value: Any) -> str:
    """Render one cell: see the module docstring for the conventions."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return MISSING
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        value = float(value)
        if key.startswith("latency") or key.endswith("_ms"):
            return f"{value:.0f}"
        if key in _PLAIN:
            return f"{value:.3f}"
        if (
            key in METRIC_KEYS
            or key in _PERCENT
            or key.startswith("share")
            or key.endswith("_share")
            or key in ("localized", "uncertain", "not_found")
        ):
            return f"{100 * value:.1f}"
        return f"{value:.3g}"
    if isinstance(value, (list, tuple, set, frozenset)):
        return ", ".join(str(v) for v in value) if value else MISSING
    return str(value)


def _escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str | tuple[str, str]]) -> str:
    """A GitHub Markdown table. ``columns`` are keys or ``(key, header)`` pairs; a key without a
    header uses ``LABELS`` (or the key). Cells go through ``format_value``. Numbers are right
    aligned. Returns the table with a trailing newline."""
    spec = [(c, LABELS.get(c, c)) if isinstance(c, str) else (c[0], c[1]) for c in columns]
    cells = [[_escape(format_value(key, row.get(key))) for key, _ in spec] for row in rows]
    numeric = [
        all(isinstance(row.get(key), (int, float, np.number)) or row.get(key) is None for row in rows)
        and any(row.get(key) is not None for row in rows)
        for key, _ in spec
    ]
    lines = [
        "| " + " | ".join(_escape(header) for _, header in spec) + " |",
        "|" + "|".join("---:" if right else "---" for right in numeric) + "|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in cells]
    return "\n".join(lines) + "\n"


def ablation_rows(ablation: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Flatten ``[{tests, metrics}]`` into table rows, the baseline (no tests) first, the rest
    in the given order. The ``tests`` cell names the tests, or the baseline."""
    ordered = sorted(ablation, key=lambda item: bool(item.get("tests")))
    return [
        {"tests": " + ".join(item["tests"]) if item.get("tests") else BASELINE, **dict(item.get("metrics", {}))}
        for item in ordered
    ]


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (set, frozenset)):
        return sorted(_jsonable(v) for v in value)
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_jsonable(v) for v in value.tolist()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, Path):
        return str(value)
    return value


def _summary_markdown(
    metrics: Mapping[str, Any],
    ablation: Sequence[Mapping[str, Any]] | None,
    meta: Mapping[str, Any],
    summary: Mapping[str, Any],
) -> str:
    parts = ["# Wayfinder evaluation\n"]
    if meta:
        parts.append(
            markdown_table(
                [{"key": k, "value": format_value(k, v)} for k, v in meta.items()], [("key", "run"), ("value", "value")]
            )
        )
    keys = [k for k in METRIC_KEYS if k in metrics] + [k for k in metrics if k not in METRIC_KEYS]
    parts.append("## Metrics\n")
    parts.append(
        markdown_table(
            [{"metric": LABELS.get(k, k), "value": format_value(k, metrics[k])} for k in keys],
            [("metric", "metric"), ("value", "value")],
        )
    )
    shares = summary["status_shares"]
    parts.append("## Status shares\n")
    parts.append(markdown_table([shares], ["localized", "uncertain", "not_found"]))
    confident = summary["calibration"]["confident"]
    if confident["count"]:
        parts.append(
            f"Answers with confidence >= {confident['threshold']:.2f}: "
            f"{format_value('share', confident['share'])} % of questions, "
            f"{format_value('share', confident['precision'])} % correct.\n"
        )
    if ablation:
        rows = ablation_rows(ablation)
        present = [k for k in METRIC_KEYS if any(k in row for row in rows)]
        parts.append("## Ablation\n")
        parts.append(markdown_table(rows, ["tests", *present]))
    if summary["confusions"]:
        parts.append("## Most-confused places\n")
        parts.append(
            markdown_table(
                summary["confusions"], [("true", "true place"), ("predicted", "answered"), ("count", "count")]
            )
        )
    distractors = summary.get("distractors")
    if distractors:
        parts.append("## Out-of-map photos\n")
        row = {
            "count": distractors["count"],
            "share_not_found": distractors["share_not_found"],
            "share_uncertain": distractors["share_uncertain"],
            "share_localized_distractor": distractors["share_localized"],
        }
        parts.append(
            markdown_table(
                [row], [("count", "photos"), "share_not_found", "share_uncertain", "share_localized_distractor"]
            )
        )
    parts.append("## Plots\n")
    parts.append(
        f"![PR curve]({FILES['pr']}) ![Reliability]({FILES['reliability']}) ![Confusion]({FILES['confusion']})\n"
    )
    return "\n".join(parts)


def write_report(
    out_dir: str | PathLike[str],
    metrics: Mapping[str, Any],
    ablation: Sequence[Mapping[str, Any]] | None,
    meta: Mapping[str, Any],
    answers: Sequence[Answer],
) -> dict[str, Path]:
    """Write ``report.json``, ``summary.md`` and the PR, reliability and confusion PNGs into
    ``out_dir`` (created if needed). ``metrics`` is the headline figures (usually
    ``summarize(answers)["metrics"]``); confusions, calibration and the curves are computed from
    ``answers``. ``ablation`` rows are ``{"tests": [...], "metrics": {...}}``; the one with no
    tests is the baseline and is written first. Returns ``{kind: path}`` (keys of ``FILES``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(answers)
    report: dict[str, Any] = {"metrics": dict(metrics)}
    if ablation is not None:
        report["ablation"] = [
            {"tests": list(item.get("tests", [])), "metrics": dict(item.get("metrics", {}))}
            for item in sorted(ablation, key=lambda item: bool(item.get("tests")))
        ]
    report["meta"] = dict(meta)
    for key in ("confusions", "calibration", "status_shares", "latency_ms", "pr_curve", "counts", "distractors"):
        report[key] = summary[key]
    paths = {kind: out / name for kind, name in FILES.items()}
    paths["json"].write_text(json.dumps(_jsonable(report), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    paths["summary"].write_text(_summary_markdown(metrics, ablation, meta, summary), encoding="utf-8")
    plot_pr(summary["pr_curve"], paths["pr"])
    plot_reliability(summary["calibration"]["bins"], paths["reliability"])
    plot_confusion(answers, paths["confusion"])
    return paths


def format_coverage_report(report: dict[str, Any]) -> str:
    """A plain-text table of the report, flags first (for the CLI)."""
    rows = [
        {
            "tag": p["tag"],
            "images": p["images"],
            "walks": p["walks"],
            "mean_features": f"{p['mean_features']:.0f}",
            "sampled": p["sampled"],
            "self": "-" if p["self_localization"] is None else f"{100 * p['self_localization']:.0f}",
            "confused": ", ".join(f"{c['tag']} ({100 * c['share']:.0f}%)" for c in p["confused_with"][:3]),
        }
        for p in report["places"]
    ]
    rate = report["self_localization"]
    shown = "-" if rate is None else f"{100 * rate:.1f}%"
    lines = [
        f"building {report['building_id']} (index v{report['index_version']}): {len(rows)} places, "
        f"{report['flagged_places']} flagged, self-localization {shown} "
        f"over {report['sampled']} images in {report['seconds']:.1f}s",
        "",
    ]
    lines += [f"- {flag}" for flag in report["flags"]] or ["no flags"]
    lines.append("")
    lines.append(
        markdown_table(
            rows,
            [
                ("tag", "place"),
                ("images", "images"),
                ("walks", "walks"),
                ("mean_features", "features/image"),
                ("sampled", "asked"),
                ("self", "self-localized %"),
                ("confused", "confused with"),
            ],
        )
    )
    return "\n".join(lines)
