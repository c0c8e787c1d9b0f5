"""The product benchmarks (``bench/``) stay runnable as ``python -m bench.NAME``: each imports
without ``sys.path`` edits, takes ``--json PATH``, and the shared JSON writer and loopback
check do what the benchmarks rely on. The benchmarks themselves are too heavy for the suite."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench import common

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = [
    "latency",
    "load",
    "ingest_train",
    "kmeans",
    "cold_load",
    "replicas",
    "coverage_contention",
    "fuzz",
    "graph_lock",
    "odometry",
    "journey",
]


@pytest.mark.parametrize("name", BENCHMARKS)
def test_each_benchmark_has_help_with_a_json_option(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    module = importlib.import_module(f"bench.{name}")
    with pytest.raises(SystemExit) as exit_:
        module.main(["--help"])
    assert exit_.value.code == 0
    assert "--json PATH" in capsys.readouterr().out


def test_the_module_form_runs_from_the_repository_root() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "bench.load", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "--clients" in done.stdout


def test_no_benchmark_edits_sys_path() -> None:
    edits = [p.name for p in (ROOT / "bench").glob("*.py") if "sys.path" in p.read_text()]
    assert edits in ([], ["readme_results.py"])


def test_write_json_records_the_figures_and_the_machine(tmp_path: Path) -> None:
    out = tmp_path / "deep" / "figures.json"
    common.write_json(out, "latency", {"single_p50_ms": 71.5, "errors": 0, "missing": None})
    written = json.loads(out.read_text())
    assert written["benchmark"] == "latency"
    assert written["figures"] == {"single_p50_ms": 71.5, "errors": 0, "missing": None}
    assert written["machine"]["cores"] >= 1
    common.write_json(None, "latency", {"x": 1})  # no path: nothing written, no error


@pytest.mark.parametrize("url", ["http://127.0.0.1:8000", "http://localhost:9/x", "http://[::1]:8000"])
def test_loopback_urls_are_accepted(url: str) -> None:
    common.check_loopback(url)


@pytest.mark.parametrize("url", ["http://example.com:8000", "http://10.0.0.5:8000", "https://192.168.1.2"])
def test_other_hosts_are_refused(url: str) -> None:
    with pytest.raises(SystemExit, match="loopback"):
        common.check_loopback(url)
