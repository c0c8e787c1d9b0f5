"""Regenerate the README's accuracy tables from ``wayfinder eval`` reports.

Nothing in the tables is typed by hand: this reads each ``report.json`` and
rewrites the text between ``<!-- results:start -->`` and ``<!-- results:end -->``.

    python bench/readme_results.py --stride OUT1 --heldout OUT2 --corridor OUT3 [--readme README.md]

where OUT1..3 are the ``--out`` folders of the commands printed in the tables.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.evaluation.report import BASELINE, ablation_rows, markdown_table  # noqa: E402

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


def _load(folder: Path | None) -> dict[str, Any] | None:
    if folder is None or not (folder / "report.json").exists():
        return None
    return json.loads((folder / "report.json").read_text())


def _headline(report: dict[str, Any], label: str) -> dict[str, Any]:
    return {"tests": label, **report["metrics"]}


def _meta_line(report: dict[str, Any]) -> str:
    meta = report.get("meta", {})
    counts = meta.get("counts", {})
    index = meta.get("index") or {}
    train = index.get("train", {})
    seconds = meta.get("seconds", {})
    # A report made from uncommitted code says so ("+dirty"), and the table must too.
    sha, mark, suffix = str(meta.get("git_commit", "?")).partition("+")
    commit = sha[:12] + mark + suffix
    return (
        f"Commit `{commit}`; {counts.get('gallery', '?')} mapped images, "
        f"{counts.get('questions', '?')} questions, {train.get('vocabulary_size', '?')} words; map built "
        f"and trained in {seconds.get('build', 0):.0f} s (training {train.get('seconds', 0):.0f} s), "
        f"questions asked in {seconds.get('questions', 0):.0f} s."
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
    """One dataset's table: title, the command that made it, the ablation rows (or the
    headline), the out-of-map photos when they were asked, and the run's provenance."""
    out = [f"{lead}#### {title}\n\n", f"`{command}`\n\n"]
    rows = ablation_rows(report.get("ablation", [])) or [_headline(report, default_label)]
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


def render(stride: dict | None, heldout: dict | None, corridor: dict | None) -> str:
    ie = (
        "wayfinder eval ../shared/datasets/ie-tower-dev/manifest.csv --graph ../shared/datasets/ie-tower-dev/graph.json"
    )
    out: list[str] = []
    if stride is not None:
        out.append(
            _section(
                stride,
                "ie-tower-dev, stride split (gallery = `split=gallery`, questions = `split=query`)",
                f"{ie} --protocol stride --tests ablation --sequence 3 --out eval/stride",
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
                f"{ie} --protocol heldout-walk --tests ablation --sequence 3 "
                "--distractors ../shared/datasets/corridor/query --out eval/heldout",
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
                "wayfinder eval ../shared/datasets/corridor/manifest.csv --protocol retrieval --tests ablation "
                "--distractors ../shared/datasets/ie-tower-dev/images/floor10 --out eval/corridor",
                RETRIEVAL_COLUMNS,
                "default tests",
                "IE Tower floor-10 frames asked against this Corridor map",
            )
        )
    out.append("\n#### Published anchors (from `../shared/datasets/README.md`)\n\n")
    out.append(
        markdown_table(
            [
                {
                    "what": "ie-tower-dev: DINOv2 ViT-S/14 + faiss, whole 25-level building, stride split",
                    "figure": "floor top-1 52.8 %, top-5 72.0 %",
                },
                {
                    "what": "corridor Recall@1: HybridNet / AMOSNet / DenseVLAD / NetVLAD / HOG",
                    "figure": "0.901 / 0.847 / 0.703 / 0.676 / 0.477",
                },
            ],
            [("what", "method"), ("figure", "published")],
        )
    )
    out.append(f"\n({BASELINE}: the thesis's baseline; the other rows add tests to it.)\n")
    return "".join(out)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stride", type=Path)
    parser.add_argument("--heldout", type=Path)
    parser.add_argument("--corridor", type=Path)
    parser.add_argument("--readme", type=Path, default=Path(__file__).resolve().parents[1] / "README.md")
    args = parser.parse_args()
    text = args.readme.read_text()
    if START not in text or END not in text:
        print(f"{args.readme} has no {START} ... {END} section", file=sys.stderr)
        return 2
    body = render(_load(args.stride), _load(args.heldout), _load(args.corridor))
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    args.readme.write_text(f"{head}{START}\n{body}{END}{tail}")
    print(body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
