"""The git revision in every results file names the checkout the code runs from, and only that."""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
from pathlib import Path

import pytest

import shared.provenance
from shared.provenance import git_revision

ROOT = Path(__file__).resolve().parents[2]


def git(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)


@pytest.fixture
def needs_git() -> None:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")


def test_the_checkout_gives_its_revision(needs_git):
    if git(ROOT, "ls-files", "--error-unmatch", "shared/provenance.py").returncode != 0:
        pytest.skip("not running from a git checkout")
    head = git(ROOT, "rev-parse", "HEAD").stdout.strip()
    assert re.fullmatch(rf"{head}(-dirty)?", git_revision())


def test_an_installed_copy_inside_another_work_tree_is_unknown(tmp_path, needs_git):
    """A virtual environment inside a lab project's repository: the project's HEAD is not etdeepc's."""
    identity = ("-c", "user.name=lab", "-c", "user.email=lab@example.org")
    assert git(tmp_path, "init", "-q").returncode == 0
    assert git(tmp_path, *identity, "commit", "-q", "--allow-empty", "-m", "lab project").returncode == 0
    site = tmp_path / ".venv" / "site" / "shared"
    site.mkdir(parents=True)
    copy = shutil.copy(shared.provenance.__file__, site / "provenance.py")
    spec = importlib.util.spec_from_file_location("installed_provenance", copy)
    installed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(installed)
    assert installed.git_revision() == "unknown"
