"""PNG plots of an evaluation run, drawn with matplotlib's Agg backend.

Figures are built as ``matplotlib.figure.Figure`` objects on a ``FigureCanvasAgg``: no pyplot,
no global backend switch, no display needed, and safe to call from worker threads.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from app.evaluation.metrics import Answer, PRCurve

__all__ = ["plot_pr", "plot_reliability", "plot_confusion"]

NO_PLACE = "(none)"


def _save(figure: Figure, path: str | PathLike[str]) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(figure)
    figure.savefig(out, format="png", dpi=120)
    return out


def plot_pr(curve: PRCurve | Mapping[str, Any], path: str | PathLike[str]) -> Path:
    """Precision against recall over the confidence sweep (``metrics.pr_curve``, or its
    ``to_dict()``). Returns the PNG path."""
    if isinstance(curve, PRCurve):
        recall, precision = curve.recall, curve.precision
    else:
        recall, precision = np.asarray(curve["recall"], float), np.asarray(curve["precision"], float)
    figure = Figure(figsize=(5, 4.5), layout="constrained")
    ax = figure.add_subplot()
    if len(recall):
        ax.step(np.r_[0.0, recall], np.r_[precision[0], precision], where="pre", color="tab:blue")
        ax.plot(recall, precision, ".", color="tab:blue", markersize=3)
    else:
        ax.text(0.5, 0.5, "no answers named a place", ha="center", va="center")
    ax.set(
        xlim=(0, 1),
        ylim=(0, 1.02),
        xlabel="recall (correct and accepted / all questions)",
        ylabel="precision",
        title="Precision / recall over confidence",
    )
    ax.grid(alpha=0.3)
    return _save(figure, path)


def plot_reliability(bins: Sequence[Mapping[str, Any]], path: str | PathLike[str]) -> Path:
    """Reliability diagram from ``metrics.reliability``: observed accuracy per confidence bin
    against the diagonal, with bin counts below. Returns the PNG path."""
    figure = Figure(figsize=(5, 5.5), layout="constrained")
    top, bottom = figure.subplots(2, 1, sharex=True, height_ratios=[3, 1])
    lower = np.array([b["lower"] for b in bins], float)
    width = np.array([b["upper"] - b["lower"] for b in bins], float)
    counts = np.array([b["count"] for b in bins], float)
    accuracy = np.array([b["accuracy"] if b["count"] else 0.0 for b in bins], float)
    confidence = np.array([b["mean_confidence"] if b["count"] else np.nan for b in bins], float)
    top.bar(
        lower, accuracy, width=width, align="edge", edgecolor="black", color="tab:blue", alpha=0.7, label="accuracy"
    )
    top.plot(confidence, confidence, "o", color="tab:red", markersize=4, label="mean confidence")
    top.plot([0, 1], [0, 1], "--", color="gray", label="perfect calibration")
    top.set(xlim=(0, 1), ylim=(0, 1), ylabel="share correct", title="Reliability")
    top.legend(loc="upper left", fontsize="small")
    bottom.bar(lower, counts, width=width, align="edge", edgecolor="black", color="tab:gray")
    bottom.set(xlabel="confidence", ylabel="answers")
    return _save(figure, path)


def plot_confusion(answers: Sequence[Answer], path: str | PathLike[str], max_places: int = 30) -> Path:
    """Confusion matrix of true place (rows) against top place (columns), row-normalized, over
    the in-map answers. Only the ``max_places`` most frequent true places are drawn (a column
    ``(none)`` holds answers with no place at all). Returns the PNG path."""
    in_map = [a for a in answers if not a.is_distractor]
    frequent = [
        t
        for t, _ in sorted(Counter(a.question_tag for a in in_map).items(), key=lambda item: (-item[1], item[0]))[
            :max_places
        ]
    ]
    places = sorted(frequent)
    rows = {tag: i for i, tag in enumerate(places)}
    predicted = sorted(
        {a.top_place for a in in_map if a.question_tag in rows and a.top_place is not None} | set(places)
    )
    if len(predicted) > max_places:
        # Keep the drawn true places plus the most frequent other predictions.
        others = Counter(
            a.top_place
            for a in in_map
            if a.question_tag in rows and a.top_place is not None and a.top_place not in rows
        )
        extra = [t for t, _ in others.most_common(max(0, max_places - len(places)))]
        predicted = sorted(set(places) | set(extra))
    columns = {tag: j for j, tag in enumerate([*predicted, NO_PLACE])}
    matrix = np.zeros((len(places), len(columns)), np.float64)
    for a in in_map:
        if a.question_tag not in rows:
            continue
        column = columns.get(a.top_place if a.top_place is not None else NO_PLACE)
        if column is not None:
            matrix[rows[a.question_tag], column] += 1
    totals = matrix.sum(axis=1, keepdims=True)
    shares = np.divide(matrix, totals, out=np.zeros_like(matrix), where=totals > 0)

    side = max(4.0, 0.28 * len(columns) + 2.5)
    figure = Figure(figsize=(side, max(3.5, 0.28 * len(places) + 2.5)), layout="constrained")
    ax = figure.add_subplot()
    if places:
        image = ax.imshow(shares, cmap="Blues", vmin=0, vmax=1, aspect="auto", interpolation="nearest")
        figure.colorbar(image, ax=ax, label="share of the true place's questions")
        labels = list(columns)
        ax.set_xticks(range(len(labels)), labels, rotation=90, fontsize=6)
        ax.set_yticks(range(len(places)), places, fontsize=6)
    else:
        ax.text(0.5, 0.5, "no in-map answers", ha="center", va="center")
    ax.set(xlabel="top place", ylabel="true place", title="Place confusion")
    return _save(figure, path)
