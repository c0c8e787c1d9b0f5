"""Regenerate the results tables from ``wayfinder eval`` reports.

Nothing in the tables is typed by hand: this reads each ``report.json`` and rewrites the
text between ``<!-- results:start -->`` and ``<!-- results:end -->`` in two files:

- the README: one table of the current headline figures, beside the targets and the
  published anchors of ``../shared/datasets/README.md``;
- ``docs/results/accuracy.md``: every protocol's full ablation table, with the command
  that made it.

    python bench/readme_results.py --stride OUT1 --heldout OUT2 --corridor OUT3 \
        [--readme README.md] [--accuracy docs/results/accuracy.md]

where OUT1..3 are the ``--out`` folders of the commands printed in ``docs/results/accuracy.md``.
A report that is not given (or has no ``report.json``) leaves its rows out, and says so.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.evaluation.report import BASELINE, ablation_rows, format_value, markdown_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- results:start -->", "<!-- results:end -->"
COLUMNS = [
    "tests",
    "place_top1",
    "place_top5",
    "floor_top1",
    "precision_when_localized",
    "share_localized",
    "wrong_localized_share",
    "pr_auc",
    "ece",
    "latency_ms_p50",
    "latency_ms_p95",
]
RETRIEVAL_COLUMNS = [
    "tests",
    "recall_at_1",
    "recall_at_5",
    "recall_at_10",
    "share_localized",
    "pr_auc",
    "latency_ms_p50",
]
# The serving default for one photo, and with the sequence test on top (the headline rows).
ONE_PHOTO = ("homography", "query_expansion", "graph")
SEQUENCES = (*ONE_PHOTO, "sequence")

IE = "wayfinder eval ../shared/datasets/ie-tower-dev/manifest.csv --graph ../shared/datasets/ie-tower-dev/graph.json"
COMMANDS = {
    "stride": f"{IE} --protocol stride --tests ablation --sequence 3 --out eval/stride",
    "heldout": f"{IE} --protocol heldout-walk --tests ablation --sequence 3 "
    "--distractors ../shared/datasets/corridor/query --out eval/heldout",
    "corridor": "wayfinder eval ../shared/datasets/corridor/manifest.csv --protocol retrieval --tests ablation "
    "--distractors ../shared/datasets/ie-tower-dev/images/floor10 --out eval/corridor",
}
ANCHOR_FLOOR = "DINOv2 ViT-S/14 + faiss, whole 25-level building: floor top-1 52.8 %, top-5 72.0 %"
ANCHOR_CORRIDOR = "HybridNet 90.1 %, AMOSNet 84.7 %, DenseVLAD 70.3 %, NetVLAD 67.6 %, HOG 47.7 %"


def _load(folder: Path | None) -> dict[str, Any] | None:
    if folder is None or not (folder / "report.json").exists():
        return None
    return json.loads((folder / "report.json").read_text())


def _metrics_of(report: dict[str, Any] | None, tests: tuple[str, ...]) -> dict[str, Any] | None:
    """The metrics of the ablation item whose tests are exactly ``tests`` (or of the headline
    when the run had no ablation), with the report's ``metrics_full_length`` under ``"full"``
    when ``tests`` are the run's headline tests."""
    if report is None:
        return None
    headline = tuple(str(report.get("meta", {}).get("headline_tests", "")).split(","))
    # The report keeps the full-length figures of its headline tests only.
    full = report.get("metrics_full_length") if tests == headline else None
    for item in report.get("ablation") or []:
        if tuple(item.get("tests", ())) == tests:
            return {**item.get("metrics", {}), "full": full}
    if not report.get("ablation") and tests == headline:
        return {**report.get("metrics", {}), "full": full}
    return None


def _pct(metrics: dict[str, Any] | None, key: str) -> str | None:
    if not metrics or metrics.get(key) is None:
        return None
    return f"{format_value(key, metrics[key])} %"


def _plain(metrics: dict[str, Any] | None, key: str) -> str | None:
    if not metrics or metrics.get(key) is None:
        return None
    return format_value(key, metrics[key])


def _at_precision(metrics: dict[str, Any] | None) -> str | None:
    share, precision = _pct(metrics, "share_localized"), _pct(metrics, "precision_when_localized")
    return f"{share} at {precision} precision" if share and precision else None


def _with_full(metrics: dict[str, Any] | None, render: Callable[[dict[str, Any] | None], str | None]) -> str | None:
    """``render(metrics)``, followed by the same figure over the questions that have every photo."""
    text = render(metrics)
    full = (metrics or {}).get("full")
    if text is None or not full:
        return text
    return f"{text} ({render(full)} on the {full.get('questions')} with 3 photos)"


def _not_found(report: dict[str, Any] | None) -> str | None:
    summary = (report or {}).get("distractor_summary") or (report or {}).get("distractors")
    if not summary or not summary.get("count"):
        return None
    return f"{format_value('share', summary['share_not_found'])} % of {summary['count']}"


def headline_table(stride: dict | None, heldout: dict | None, corridor: dict | None) -> str:
    """The README's one table: each headline figure beside its target and published anchor."""
    s1, s3 = _metrics_of(stride, ONE_PHOTO), _metrics_of(stride, SEQUENCES)
    h1, h3 = _metrics_of(heldout, ONE_PHOTO), _metrics_of(heldout, SEQUENCES)
    c1 = _metrics_of(corridor, ONE_PHOTO)
    outside = [text for text in (_not_found(heldout), _not_found(corridor)) if text]
    rows = [
        ("Place top-1, ie-tower-dev stride split", _pct(s1, "place_top1"),
         _with_full(s3, lambda m: _pct(m, "place_top1")), "88 %; 96 % with 3 photos", "–"),
        ("Floor top-1, ie-tower-dev stride split", _pct(s1, "floor_top1"), _pct(s3, "floor_top1"), "90 %",
         ANCHOR_FLOOR),
        ("Localized, ie-tower-dev stride split", _at_precision(s1), _at_precision(s3), "80 % at 97 % precision", "–"),
        ("Calibration error (ECE), ie-tower-dev stride split", _plain(s1, "ece"),
         _with_full(s3, lambda m: _plain(m, "ece")), "0.05", "–"),
        ("Localized and wrong, ie-tower-dev held-out walks", _pct(h1, "wrong_localized_share"),
         _pct(h3, "wrong_localized_share"), "at most 3 %", "–"),
        ("Out-of-map photos answered `not_found` (Corridor frames against IE Tower, IE Tower frames against Corridor)",
         " and ".join(outside) or None, None, "95 %", "–"),
        ("Recall@1, Corridor (right within +-2 frames)", _pct(c1, "recall_at_1"), None, "90 %", ANCHOR_CORRIDOR),
    ]  # fmt: skip
    kept = [row for row in rows if row[1] is not None or row[2] is not None]
    table = markdown_table(
        [dict(zip(("what", "one", "three", "target", "anchor"), row, strict=True)) for row in kept],
        [
            ("what", "measure"),
            ("one", "one photo"),
            ("three", "up to 3 photos"),
            ("target", "target"),
            ("anchor", "published anchor"),
        ],
    )
    sizes = [
        f"{name}: {_size_line(report)}"
        for name, report in (("stride", stride), ("held-out", heldout), ("Corridor", corridor))
        if report is not None
    ]
    return (
        f"{table}\n"
        "One photo: homography, query expansion and the graph test (the serving default); up to 3 photos: "
        "the sequence test on top. " + "; ".join(sizes) + ".\n"
    )


def _size_line(report: dict[str, Any]) -> str:
    meta = report.get("meta", {})
    counts = meta.get("counts", {})
    train = (meta.get("index") or {}).get("train", {})
    return (
        f"{counts.get('gallery', '?')} mapped images, {counts.get('questions', '?')} questions, "
        f"{train.get('vocabulary_size', '?')} words"
    )


def _meta_line(report: dict[str, Any]) -> str:
    seconds = report.get("meta", {}).get("seconds", {})
    train = (report.get("meta", {}).get("index") or {}).get("train", {})
    # A report made from uncommitted code says so, and the table must too.
    dirty = " Made from uncommitted code." if "+" in str(report.get("meta", {}).get("git_commit", "")) else ""
    return (
        f"{_size_line(report)}; map built and trained in {seconds.get('build', 0):.0f} s (training "
        f"{train.get('seconds', 0):.0f} s), questions asked in {seconds.get('questions', 0):.0f} s.{dirty}"
    )


def _section(
    report: dict[str, Any],
    title: str,
    command: str,
    columns: list[str],
    default_label: str,
    distractor_label: str,
    lead: str = "\n",
    full_length: bool = False,
) -> str:
    """One protocol's table: title, the command that made it, the ablation rows (or the
    headline), the out-of-map photos when they were asked, and the run's size and times."""
    out = [f"{lead}## {title}\n\n", f"`{command}`\n\n"]
    rows = ablation_rows(report.get("ablation", [])) or [{"tests": default_label, **report["metrics"]}]
    out.append(markdown_table(rows, columns))
    full = report.get("metrics_full_length") if full_length else None
    if full:
        out.append(
            f"\nOnly the {full.get('questions')} questions that really have 3 photos (the others have "
            "1 or 2, because query frames are every ~5th frame of short walks), every test on:\n\n"
        )
        out.append(markdown_table([{"tests": "all four tests", **full}], columns))
    distractors = report.get("distractors")
    if distractors and distractors.get("count"):
        out.append(f"\nOut-of-map photos ({distractor_label}):\n\n")
        out.append(markdown_table([distractors], [k for k in distractors if not isinstance(distractors[k], dict)]))
    out.append("\n" + _meta_line(report) + "\n")
    return "".join(out)


def full_tables(stride: dict | None, heldout: dict | None, corridor: dict | None) -> str:
    """``docs/results/accuracy.md``'s tables: every ablation row of each protocol."""
    out: list[str] = []
    if stride is not None:
        out.append(
            _section(
                stride,
                "ie-tower-dev, stride split (gallery = `split=gallery`, questions = `split=query`)",
                COMMANDS["stride"],
                COLUMNS,
                "default",
                "photos from elsewhere",
                lead="",
                full_length=True,
            )
        )
    if heldout is not None:
        out.append(
            _section(
                heldout,
                "ie-tower-dev, held-out walks (each multi-walk place's longest walk asked against the rest)",
                COMMANDS["heldout"],
                COLUMNS,
                "all four tests",
                "Corridor frames asked against this IE Tower map",
            )
        )
    if corridor is not None:
        out.append(
            _section(
                corridor,
                "corridor, retrieval (correct when the answer is within +-2 frames)",
                COMMANDS["corridor"],
                RETRIEVAL_COLUMNS,
                "default tests",
                "IE Tower floor-10 frames asked against this Corridor map",
            )
        )
    out.append(f"\n({BASELINE}: the thesis's baseline; the other rows add tests to it.)\n")
    return "".join(out)


def rewrite(path: Path, body: str) -> None:
    """Replace the text between the markers of ``path`` by ``body``."""
    text = path.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"{path} has no {START} ... {END} section")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{START}\n{body}{END}{tail}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stride", type=Path, help="--out folder of the stride command")
    parser.add_argument("--heldout", type=Path, help="--out folder of the held-out-walk command")
    parser.add_argument("--corridor", type=Path, help="--out folder of the Corridor command")
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md", help="default: the checkout's README.md")
    parser.add_argument(
        "--accuracy",
        type=Path,
        default=ROOT / "docs" / "results" / "accuracy.md",
        help="default: the checkout's docs/results/accuracy.md",
    )
    args = parser.parse_args(argv)
    reports = {name: _load(getattr(args, name)) for name in ("stride", "heldout", "corridor")}
    if not any(reports.values()):
        parser.error("no report.json found: give at least one of --stride, --heldout, --corridor")
    for name, report in reports.items():
        if report is None:
            print(f"readme_results: no {name} report, its rows are left out", file=sys.stderr)
    summary = headline_table(**reports)
    rewrite(args.readme, summary)
    rewrite(args.accuracy, full_tables(**reports))
    print(summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
