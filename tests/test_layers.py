"""The import contracts of pyproject.toml ([tool.importlinter]): the tree keeps them, and a
wrong-way import breaks them, so the suite fails on one as CI's ``lint-imports`` does."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--no-logo", str(ROOT / "pyproject.toml")],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_tree_keeps_every_import_contract() -> None:
    done = _lint(ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 broken" in done.stdout


def test_a_wrong_way_import_breaks_a_contract(tmp_path: Path) -> None:
    # A tree with the package layout and one import pointing up: vision -> services.
    files = {
        "app/__init__.py": "",
        "app/main.py": "import app.api\n",
        "app/api/__init__.py": "import app.services\n",
        "app/services/__init__.py": "",
        "app/services/coverage.py": "",
        "app/evaluation/__init__.py": "",
        "app/vision/__init__.py": "from app.services import coverage\n",
        "app/navigation/__init__.py": "",
        "app/db.py": "",
        "app/models/__init__.py": "",
        "app/cli/__init__.py": "import app.services\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    done = _lint(tmp_path)
    assert done.returncode != 0
    assert "app.vision is not allowed to import app.services" in done.stdout, done.stdout + done.stderr
