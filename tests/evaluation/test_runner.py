"""``wayfinder eval`` end to end on a tiny synthetic manifest: in process, and over HTTP."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from app.evaluation.manifest import ManifestRow
from app.evaluation.metrics import METRIC_KEYS
from app.evaluation.runner import EvalOptions, ablation_subsets, run_eval, synthesize_graph, to_answer
from tests.conftest import ADMIN_TOKEN, graph_for
from tests.utils import scenes

N_PLACES = 3
FRAMES = 6


def write_dataset(folder: Path, document: dict | None = None) -> tuple[Path, Path]:
    """One walk of 6 frames per place, odd frames gallery, even frames query; the places are
    ``document``'s nodes (a graph document, written as graph.json), by default 3 in a row,
    each on its own floor."""
    if document is None:
        document = graph_for([f"place-{p}" for p in range(N_PLACES)])
        for p, node in enumerate(document["nodes"]):
            node["floor"] = p
    records = []
    for p, node in enumerate(document["nodes"]):
        tag = node["tag"]
        texture = scenes.place_texture(100 + p)
        for frame, image in enumerate(scenes.sequence(texture, 1000 * (p + 1), FRAMES), start=1):
            path = folder / "images" / f"{tag}-{frame}.jpg"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(scenes.encode_jpeg(image))
            records.append(
                {
                    "path": f"images/{path.name}",
                    "tag": tag,
                    "floor": node["floor"],
                    "walk": f"walk-{p}",
                    "frame": frame,
                    "split": "gallery" if frame % 2 else "query",
                }
            )
    manifest = folder / "manifest.csv"
    with manifest.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(records[0]))
        writer.writeheader()
        writer.writerows(records)
    graph = folder / "graph.json"
    graph.write_text(json.dumps(document))
    return manifest, graph


def write_distractors(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(2):
        (folder / f"elsewhere-{i}.png").write_bytes(scenes.encode_png(scenes.place_texture(9000 + i)))
    return folder


def test_ablation_subsets_put_the_baseline_first():
    single = ablation_subsets(1)
    assert len(single) == 8 and single[0] == () and "sequence" not in {t for s in single for t in s}
    assert single[-1] == ("homography", "query_expansion", "graph")
    assert len(ablation_subsets(3)) == 16 and ablation_subsets(3)[0] == ()


def test_to_answer_keeps_the_ranking_when_not_found():
    row = ManifestRow(path=Path("/x.jpg"), tag="a")
    body = {
        "status": "not_found",
        "tag": None,
        "confidence": 0.0,
        "candidates": [{"tag": "b"}, {"tag": "a"}],
        "matches": [{"tag": "b"}, {"tag": "b"}, {"tag": "a"}],
        "timings_ms": {"rank": 1.0, "total": 5.0},
    }
    answer = to_answer(row, body, {"a": 1, "b": 2})
    assert answer.predicted_tag is None and not answer.correct
    assert answer.top_places() == ["b", "a"]
    assert answer.ranked_image_tags == ("b", "b", "a")
    assert (answer.true_floor, answer.predicted_floor) == (1, 2)
    assert answer.total_latency_ms == 5.0


def test_synthesized_graph_has_one_node_per_tag():
    rows = [
        ManifestRow(path=Path("/1"), tag="c001"),
        ManifestRow(path=Path("/2"), tag="c000", floor=3),
        ManifestRow(path=Path("/3"), tag="c001"),
    ]
    assert synthesize_graph(rows) == {
        "nodes": [{"tag": "c000", "name": "c000", "floor": 3}, {"tag": "c001", "name": "c001", "floor": None}],
        "edges": [],
    }


def test_in_process_ablation_writes_the_report(tmp_path, settings_factory, capsys):
    manifest, graph = write_dataset(tmp_path / "data")
    distractors = write_distractors(tmp_path / "elsewhere")
    out = tmp_path / "out"
    result = run_eval(
        EvalOptions(
            manifest=manifest,
            graph=graph,
            tests="ablation",
            out=out,
            vocabulary_size=50,
            distractors=distractors,
            progress=False,
            settings=settings_factory(),
        )
    )
    report = json.loads((out / "report.json").read_text())
    assert set(report["metrics"]) <= set(METRIC_KEYS)
    for key in ("place_top1", "place_top5", "floor_top1", "share_localized", "latency_ms_p50", "latency_ms_p95"):
        assert key in report["metrics"]
    assert report["metrics"]["place_top1"] == 1.0
    assert report["metrics"]["floor_top1"] == 1.0
    rows = report["ablation"]
    assert len(rows) == 8
    assert rows[0]["tests"] == []
    assert rows[-1]["tests"] == ["homography", "query_expansion", "graph"]
    assert all("place_top1" in row["metrics"] for row in rows)
    assert report["meta"]["protocol"] == "stride"
    assert report["meta"]["counts"]["questions"] == N_PLACES * FRAMES // 2
    assert report["distractor_summary"]["count"] == 2
    for name in ("summary.md", "pr_curve.png", "reliability.png", "confusion.png"):
        assert (out / name).stat().st_size > 0
    printed = capsys.readouterr().out
    assert "baseline (ranking + majority vote)" in printed
    assert printed.index("baseline") < printed.index("homography + query_expansion + graph")
    # Every subset answered every question from the same extracted features.
    assert {len(answers) for answers in result.answers.values()} == {N_PLACES * FRAMES // 2 + 2}


def test_over_http_with_sequences(tmp_path, app_client, admin_headers):
    manifest, graph = write_dataset(tmp_path / "data")
    out = tmp_path / "out"
    result = run_eval(
        EvalOptions(
            manifest=manifest,
            graph=graph,
            sequence=2,
            tests="homography,graph,sequence",
            out=out,
            vocabulary_size=50,
            progress=False,
            client=app_client,
            token=ADMIN_TOKEN,
        )
    )
    report = json.loads((out / "report.json").read_text())
    assert report["meta"]["mode"] == "http"
    assert report["metrics"]["place_top1"] == 1.0
    assert "ablation" not in report
    full = report["metrics_full_length"]
    # Each walk has 3 query frames; the first has no earlier query frame.
    assert full["questions"] == N_PLACES * 2
    assert report["meta"]["counts"]["sequence_lengths"] == {"1": N_PLACES, "2": N_PLACES * 2}
    answers = next(iter(result.answers.values()))
    assert all("round_trip" in a.latency_ms for a in answers)
    # The temporary building is deleted at the end.
    assert app_client.get("/v1/buildings", headers=admin_headers).json()["buildings"] == []


def test_cli_eval_parses_and_runs(tmp_path, monkeypatch):
    from app import cli

    seen = {}
    monkeypatch.setattr("app.evaluation.runner.run_eval", lambda options: seen.setdefault("options", options))
    code = cli.main(
        [
            "eval",
            str(tmp_path / "m.csv"),
            "--protocol",
            "retrieval",
            "--tests",
            "ablation",
            "--limit",
            "5",
            "--out",
            str(tmp_path / "o"),
            "--no-progress",
        ]
    )
    assert code == 0
    options = seen["options"]
    assert (options.protocol, options.tests, options.limit, options.progress) == ("retrieval", "ablation", 5, False)


def test_bad_protocol_is_a_clear_error(tmp_path):
    manifest, _ = write_dataset(tmp_path)
    with pytest.raises(ValueError, match="unknown protocol"):
        run_eval(EvalOptions(manifest=manifest, protocol="nope", progress=False))


def test_both_scorers_on_one_map_in_process(tmp_path, settings_factory):
    manifest, graph = write_dataset(tmp_path / "data")
    distractors = write_distractors(tmp_path / "elsewhere")
    out = tmp_path / "out"
    result = run_eval(
        EvalOptions(
            manifest=manifest,
            graph=graph,
            tests="ablation",
            out=out,
            vocabulary_size=50,
            distractors=distractors,
            progress=False,
            settings=settings_factory(),
            scorers="tfidf,fabmap,fabmap_tag",
        )
    )
    fabmap_rows = [("fabmap",), ("fabmap", "homography"), ("fabmap_tag",), ("fabmap_tag", "homography")]
    assert list(result.answers)[-4:] == fabmap_rows and len(result.answers) == 8 + 4
    report = json.loads((out / "report.json").read_text())
    assert report["meta"]["headline_tests"] == "homography,query_expansion,graph"
    assert set(report["scorers"]) == {"tfidf", "fabmap", "fabmap_tag"}
    assert report["scorers"]["fabmap"]["tests"] == ["fabmap", "homography"]
    fab = report["scorers"]["fabmap"]["metrics"]
    # 50 words leave FAB-MAP little to tell places apart by; the figures must exist.
    assert fab["place_top1"] >= 0.5 and {"share_localized", "pr_auc", "latency_ms_p50"} <= set(fab)
    # FAB-MAP's statuses follow its own rule: localized exactly at posterior >= 0.9.
    for answer in result.answers[("fabmap", "homography")]:
        assert answer.status in ("localized", "not_found")
        assert (answer.status == "localized") == (answer.confidence >= 0.9)
    assert report["scorers"]["fabmap_tag"]["metrics"]["place_top1"] >= 0.5
    for name in ("pr_tfidf.png", "pr_fabmap.png", "pr_fabmap_tag.png"):
        assert (out / name).stat().st_size > 0


def test_fabmap_alone_over_http(tmp_path, app_client):
    manifest, graph = write_dataset(tmp_path / "data")
    result = run_eval(
        EvalOptions(
            manifest=manifest,
            graph=graph,
            tests="homography",
            out=tmp_path / "out",
            vocabulary_size=50,
            progress=False,
            client=app_client,
            token=ADMIN_TOKEN,
            scorers="fabmap",
        )
    )
    assert list(result.answers) == [("fabmap", "homography")]
    assert result.metrics["place_top1"] == 1.0


def test_unknown_scorer_is_a_clear_error(tmp_path):
    manifest, graph = write_dataset(tmp_path / "data")
    with pytest.raises(ValueError, match="unknown scorer"):
        run_eval(EvalOptions(manifest=manifest, graph=graph, out=tmp_path / "out", scorers="bm25", progress=False))


def test_fabmap_in_process_describes_photos_without_the_query_keypoint_cap(tmp_path, settings_factory):
    # The endpoint gives FAB-MAP photos every keypoint; the in-process eval must ask the same.
    manifest, graph = write_dataset(tmp_path / "data")

    def fabmap_answers(cap: int) -> list[tuple]:
        result = run_eval(
            EvalOptions(
                manifest=manifest,
                graph=graph,
                tests="homography",
                out=tmp_path / f"out{cap}",
                vocabulary_size=50,
                progress=False,
                scorers="fabmap",
                settings=settings_factory(query_max_keypoints=cap),
            )
        )
        return [(a.predicted_tag, a.confidence) for a in result.answers[("fabmap", "homography")]]

    assert fabmap_answers(0) == fabmap_answers(20)
