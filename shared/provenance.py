"""What made a result: command line, versions and git revision, recorded in every results file.

The only I/O is asking git for the revision; every results or configuration file carries this record.
"""

from __future__ import annotations

import importlib.metadata
import platform
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

_PACKAGES = ("etdeepc", "numpy", "scipy", "daqp", "clarabel", "eclipse-zenoh", "gymnasium", "stable-baselines3",
             "torch")


def git_revision() -> str:
    """``<sha>`` of the checkout this code runs from, ``<sha>-dirty`` with local changes, else 'unknown'.

    Only a checkout that tracks this very file counts: an installed copy in a virtual environment
    that happens to lie inside some git work tree (a lab project's ``.venv``) is not that tree's code.
    """
    here = Path(__file__).resolve()

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=here.parent, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()

    try:
        git("ls-files", "--error-unmatch", here.name)
        sha = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{sha}-dirty" if dirty else sha


def versions() -> dict[str, str]:
    """Installed versions of the packages that shape the numbers."""
    found = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return found


def provenance(**extra: object) -> dict[str, object]:
    """Command, time, versions and git revision, plus any ``extra`` fields (seed, ...)."""
    return {
        "command": "etdeepc " + " ".join(sys.argv[1:]),
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "git_revision": git_revision(),
        "versions": versions(),
        **extra,
    }
