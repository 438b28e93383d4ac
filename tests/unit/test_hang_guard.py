"""The suite's guard against a hanging test: it fails that test, with the stacks, and the run goes on."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

HANGING = """
import threading

def test_hangs():
    threading.Event().wait()

def test_after_it():
    assert True
"""


def test_a_hanging_test_fails_and_the_others_still_run(tmp_path: Path) -> None:
    (tmp_path / "test_hanging.py").write_text(HANGING)
    root = Path(__file__).resolve().parents[2]
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-c",
                             str(root / "pyproject.toml"), "--rootdir", str(tmp_path), "-o", "timeout=1",
                             str(tmp_path / "test_hanging.py")],
                            capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "1 failed, 1 passed" in result.stdout, result.stdout
    assert "Timeout" in result.stdout and "test_hangs" in result.stdout


def test_the_suite_runs_with_the_guard_on() -> None:
    root = Path(__file__).resolve().parents[2]
    options = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert 60 <= options["timeout"] <= 600  # above the slowest test, far below the CI's limit
