"""Pure evaluation tools behind ``wayfinder eval``: no database, no HTTP.

- ``manifest``: CSV manifest -> ``ManifestRow`` list
- ``protocols``: rows -> ``Split`` (gallery rows to map, ``Question`` list to ask):
  ``stride``, ``heldout-walk`` and ``retrieval``
- ``metrics``: ``Answer`` records -> figures (place/floor top-K, Recall@K, status shares,
  precision of localized answers, PR curve and AUC, reliability and ECE, confusions, latency)
- ``plots``: PR curve, reliability diagram and confusion matrix as PNG (matplotlib Agg)
- ``report``: ``report.json``, ``summary.md`` and the plots; ``markdown_table``

The caller (the CLI) runs the questions through a localizer and turns each reply into an
``Answer``; everything here is a function of those records.
"""

from app.evaluation.manifest import ManifestRow, read_manifest
from app.evaluation.metrics import (
    METRIC_KEYS,
    STATUSES,
    Answer,
    PRCurve,
    distractor_summary,
    expected_calibration_error,
    floor_top1,
    latency_percentiles,
    place_top_k,
    pr_auc,
    pr_curve,
    precision_above,
    precision_when_localized,
    recall_at_k,
    reliability,
    share_localized,
    status_shares,
    summarize,
    top_confusions,
    wrong_localized_share,
)
from app.evaluation.plots import plot_confusion, plot_pr, plot_reliability
from app.evaluation.protocols import (
    PROTOCOLS,
    Question,
    Split,
    held_out_walks,
    heldout_walk_split,
    retrieval_split,
    stride_split,
)
from app.evaluation.report import markdown_table, write_report

__all__ = [
    "ManifestRow",
    "read_manifest",
    "Question",
    "Split",
    "PROTOCOLS",
    "stride_split",
    "held_out_walks",
    "heldout_walk_split",
    "retrieval_split",
    "STATUSES",
    "METRIC_KEYS",
    "Answer",
    "PRCurve",
    "place_top_k",
    "floor_top1",
    "recall_at_k",
    "status_shares",
    "precision_when_localized",
    "share_localized",
    "wrong_localized_share",
    "pr_curve",
    "pr_auc",
    "reliability",
    "expected_calibration_error",
    "precision_above",
    "top_confusions",
    "latency_percentiles",
    "distractor_summary",
    "summarize",
    "plot_pr",
    "plot_reliability",
    "plot_confusion",
    "write_report",
    "markdown_table",
]
