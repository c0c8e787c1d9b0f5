"""Report files, Markdown tables and PNG plots."""

from __future__ import annotations

import json
from pathlib import Path

from app.evaluation.metrics import Answer, pr_curve, reliability, summarize
from app.evaluation.plots import plot_confusion, plot_pr, plot_reliability
from app.evaluation.report import FILES, ablation_rows, format_value, markdown_table, write_report

PNG = b"\x89PNG\r\n\x1a\n"


def answers() -> list[Answer]:
    out = []
    for i in range(40):
        tag = f"floor{i % 4}/hall"
        predicted = tag if i % 5 else f"floor{(i + 1) % 4}/hall"
        status = "localized" if i % 3 else "uncertain"
        out.append(
            Answer(
                tag,
                frozenset({tag}),
                status,
                predicted,
                (i % 10) / 10,
                ranked_tags=(predicted, tag),
                true_floor=i % 4,
                predicted_floor=int(predicted[5]),
                latency_ms={"rank": 5.0 + i, "verify": 20.0},
            )
        )
    out.append(Answer("outside", frozenset(), "not_found", None, 0.0, latency_ms={"rank": 3.0}))
    return out


def test_markdown_table() -> None:
    rows = [
        {"tests": "baseline", "place_top1": 0.8812, "ece": 0.0312, "latency_ms_p50": 71.6},
        {"tests": "a|b", "place_top1": None},
    ]
    table = markdown_table(rows, ["tests", "place_top1", ("ece", "ECE"), "latency_ms_p50"])
    assert table == (
        "| tests | place top-1 % | ECE | latency p50 ms |\n"
        "|---|---:|---:|---:|\n"
        "| baseline | 88.1 | 0.031 | 72 |\n"
        "| a\\|b | \u2013 | \u2013 | \u2013 |\n"
    )
    assert format_value("share_localized", 0.5) == "50.0"
    assert format_value("count", 3) == "3"


def test_ablation_rows_put_the_baseline_first() -> None:
    rows = ablation_rows(
        [
            {"tests": ["homography"], "metrics": {"place_top1": 0.8}},
            {"tests": [], "metrics": {"place_top1": 0.6}},
            {"tests": ["homography", "graph"], "metrics": {"place_top1": 0.85}},
        ]
    )
    assert [r["tests"] for r in rows] == ["baseline (ranking + majority vote)", "homography", "homography + graph"]
    assert rows[0]["place_top1"] == 0.6


def test_write_report(tmp_path: Path) -> None:
    data = answers()
    metrics = summarize(data)["metrics"]
    ablation = [{"tests": ["homography"], "metrics": metrics}, {"tests": [], "metrics": {"place_top1": 0.5}}]
    meta = {"protocol": "stride", "sequence": 1, "manifest": Path("/x/manifest.csv")}
    paths = write_report(tmp_path / "out", metrics, ablation, meta, data)
    assert set(paths) == set(FILES)
    report = json.loads(paths["json"].read_text())
    assert list(report)[:4] == ["metrics", "ablation", "meta", "confusions"]
    assert report["metrics"] == metrics
    assert report["ablation"][0]["tests"] == [] and report["ablation"][1]["tests"] == ["homography"]
    assert report["meta"]["manifest"] == "/x/manifest.csv"
    assert len(report["calibration"]["bins"]) == 10 and "ece" in report["calibration"]
    assert report["counts"] == {"questions": 40, "distractors": 1}
    summary = paths["summary"].read_text()
    assert "## Ablation" in summary and "| place top-1 % |" in summary
    assert summary.index("baseline (ranking + majority vote)") < summary.index("| homography |")
    assert "## Out-of-map photos" in summary
    for kind in ("pr", "reliability", "confusion"):
        assert paths[kind].read_bytes()[:8] == PNG


def test_report_without_ablation(tmp_path: Path) -> None:
    paths = write_report(tmp_path, {}, None, {}, [])
    report = json.loads(paths["json"].read_text())
    assert "ablation" not in report and report["metrics"] == {}
    assert all(paths[kind].exists() for kind in ("pr", "reliability", "confusion"))


def test_plots_accept_dicts_and_empty_input(tmp_path: Path) -> None:
    data = answers()
    assert plot_pr(pr_curve(data).to_dict(), tmp_path / "a.png").read_bytes()[:8] == PNG
    assert plot_pr(pr_curve([]), tmp_path / "b.png").exists()
    assert plot_reliability(reliability([]), tmp_path / "c.png").exists()
    assert plot_confusion(data, tmp_path / "d" / "e.png", max_places=2).exists()
    assert plot_confusion([], tmp_path / "f.png").exists()
