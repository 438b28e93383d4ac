#!/usr/bin/env python3
"""Set up the project's virtual environment (.venv) from this repository's files, then run a job.

    python3 dev.py demo   # the main job: the distributed system on the circle, then periodic vs
                          # threshold vs event-triggered DeePC over five seeds
    python3 dev.py test   # lint and the whole test suite
    python3 dev.py setup  # only create/refresh .venv
    python3 dev.py freeze # after changing a pin in pyproject.toml: resolve it, rewrite deploy/constraints.txt

Only the standard library is used here, so it runs on a fresh machine with nothing but Python.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".etdeepc-installed"
CONSTRAINTS = ROOT / "deploy" / "constraints.txt"
HEADER = """\
# Every package of the tested environment at its exact version, direct and indirect: dev.py and the
# image (deploy/Dockerfile) install with these constraints, so both get what the tests ran against.
# Written by `python3 dev.py freeze` after a pin in pyproject.toml changed; not edited by hand.
"""


def _fingerprint() -> str:
    return hashlib.sha256((ROOT / "pyproject.toml").read_bytes() + CONSTRAINTS.read_bytes()).hexdigest()


def setup(constrained: bool = True) -> None:
    """Create .venv if missing and (re)install the project, with deploy/constraints.txt unless not
    ``constrained``, when pyproject.toml or the constraints changed."""
    if not (BIN / "python").exists():
        print("creating .venv", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    if constrained and STAMP.exists() and STAMP.read_text() == _fingerprint():
        return
    pip = [str(BIN / "python"), "-m", "pip", "install", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "--upgrade", "pip"], check=True)
    subprocess.run([*pip, "-e", f"{ROOT}[dev]", *(["-c", str(CONSTRAINTS)] if constrained else [])], check=True)
    STAMP.write_text(_fingerprint() if constrained else "")


def freeze() -> None:
    """Install the project as pyproject.toml pins it and write what was installed to deploy/constraints.txt
    (the CPU build's local version tag dropped: the same pin matches either index's wheel)."""
    setup(constrained=False)
    frozen = subprocess.run([str(BIN / "python"), "-m", "pip", "freeze", "--exclude-editable"], check=True,
                            capture_output=True, text=True).stdout.splitlines()
    CONSTRAINTS.write_text(HEADER + "".join(f"{line.removesuffix('+cpu')}\n" for line in sorted(frozen, key=str.lower)))
    STAMP.write_text(_fingerprint())
    print(f"wrote {CONSTRAINTS.relative_to(ROOT)} ({len(frozen)} packages)")


def run(*cmd: str) -> int:
    """Run ``cmd[0]`` from .venv's bin directory in the repository; returns its exit status."""
    return subprocess.run([str(BIN / cmd[0]), *cmd[1:]], cwd=ROOT).returncode


def main(argv: list[str]) -> int:
    """``dev.py [demo|test|setup] [extra args]``; returns the exit status (test: lint or pytest failed)."""
    job = argv[1] if len(argv) > 1 else "test"
    if job == "freeze":
        freeze()
        return 0
    setup()
    if job == "setup":
        return 0
    if job == "test":
        lint = run("ruff", "check", ".")
        tests = run("pytest", *argv[2:])
        return lint or tests
    if job == "demo":
        learned = ["models/ppo_rho0.5_seed0/policy.zip", "models/ppo_rho1_seed0/policy.zip"]
        up = run("etdeepc", "up", "--policy", learned[1], "--rho", "1.0", *argv[2:])
        compare = run("etdeepc", "compare", "--policy", learned[0], "--policy", learned[1],
                      "--plot", "runs/compare_circle.png")
        return up or compare
    print(f"unknown job {job!r}: use demo, test, setup or freeze", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
