"""Offline input-output data for the Hankel model: ramp-and-hold excitation through the twin.

A data set is saved as one ``.npz`` file holding the arrays and a JSON metadata record (seed,
parameters, package version, sample rate), so any result can be traced to the data behind it.
"""

from __future__ import annotations

import json
import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import shared
from shared.arm.effects import NonIdealEffects
from shared.arm.fk import FKBranch
from shared.arm.ik import InverseKinematics
from shared.arm.kinematics import steps_from_lengths
from shared.arm.params import Actuator, ArmParams
from shared.arm.twin import SimArm
from shared.errors import DatasetError
from shared.files import part_of
from shared.progress import progress
from shared.references import RAMP_HOLD_RATE_HZ, ramp_and_hold_poses

log = logging.getLogger(__name__)

FORMAT = "etdeepc-dataset/1"
MAX_ABS_Y_MM = 1000.0  # a tip position over a metre from the base is no measurement of this arm (L = 93 mm)


@dataclass(frozen=True)
class Dataset:
    """Input-output record of the arm.

    Attributes:
        u_steps: (T, 3) integer motor positions applied.
        y_mm: (T, 3) measured tip positions.
        meta: provenance (format, seed, parameters, version, rate, FK branch counts).
        path: the file it was read from (None for one collected in this process).
    """

    u_steps: np.ndarray
    y_mm: np.ndarray
    meta: dict = field(default_factory=dict)
    path: Path | None = field(default=None, compare=False)

    def save(self, path: Path) -> Path:
        """Write ``path`` (.npz) atomically: a crash never leaves a half-written file."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = part_of(path)
        with tmp.open("wb") as handle:
            np.savez(handle, u_steps=self.u_steps, y_mm=self.y_mm, meta=json.dumps(self.meta))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path, max_abs_steps: float = Actuator().max_abs_steps) -> Dataset:
        """Read and check a data set written by :meth:`save`: (T, 3) finite samples, inputs within
        +-``max_abs_steps`` and tip positions within +-``MAX_ABS_Y_MM``; :class:`DatasetError` otherwise."""
        path = Path(path)
        try:
            archive = np.load(path, allow_pickle=False)
            if not isinstance(archive, np.lib.npyio.NpzFile):
                raise DatasetError(f"{path}: one .npy array, not an .npz archive of a data set")
            with archive as data:
                u, y, meta = data["u_steps"], data["y_mm"], json.loads(str(data["meta"]))
        except FileNotFoundError:
            raise DatasetError(f"{path}: no such data set file") from None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            reason = ("it holds Python objects, which are never loaded from a file" if "pickle" in str(exc)
                      else str(exc))
            raise DatasetError(f"{path}: not a readable etdeepc data set ({reason})") from None
        if not isinstance(meta, dict):
            raise DatasetError(f"{path}: meta is a JSON {type(meta).__name__}, expected an object")
        if meta.get("format") != FORMAT:
            raise DatasetError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        if not (np.issubdtype(u.dtype, np.number) and np.issubdtype(y.dtype, np.number)):
            raise DatasetError(f"{path}: u_steps ({u.dtype}) and y_mm ({y.dtype}) must be numeric")
        if u.ndim != 2 or u.shape[1] != 3 or y.shape != u.shape:
            raise DatasetError(f"{path}: u_steps {u.shape} and y_mm {y.shape} must both be (T, 3)")
        for name, values in (("u_steps", u), ("y_mm", y)):
            if not np.all(finite := np.isfinite(values)):
                row, column = np.argwhere(~finite)[0]
                raise DatasetError(f"{path}: {name}[{row}, {column}] is {values[row, column]}, not a finite number")
        if len(u) and np.max(np.abs(u)) > max_abs_steps:
            raise DatasetError(f"{path}: u_steps reaches {np.max(np.abs(u)):.6g} steps, beyond the actuator "
                               f"range +-{max_abs_steps:g}")
        if len(y) and np.max(np.abs(y)) > MAX_ABS_Y_MM:
            raise DatasetError(f"{path}: y_mm reaches {np.max(np.abs(y)):.6g} mm from the base, beyond "
                               f"+-{MAX_ABS_Y_MM:g} mm: not tip positions in mm of this arm")
        return cls(u, y, meta, path)


def is_dataset_file(path: Path) -> bool:
    """Whether ``path`` is an .npz archive holding a data set's arrays (however damaged otherwise)."""
    try:
        with zipfile.ZipFile(path) as archive:
            return {"u_steps.npy", "y_mm.npy"} <= set(archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def ramp_and_hold_steps(params: ArmParams) -> np.ndarray:
    """(1200, 3) integer step commands of the ramp-and-hold excitation, through inverse kinematics."""
    _, theta, direction = ramp_and_hold_poses()
    ik = InverseKinematics(params.module)
    steps = np.empty((len(theta), 3))
    for k in progress(range(len(theta)), desc="inverse kinematics", unit="pose"):
        steps[k] = steps_from_lengths(ik.solve(theta[k], direction[k]).lengths_mm, params.module, params.actuator)
    return np.round(steps)


def collect(params: ArmParams | None = None, seed: int = 0, effects: NonIdealEffects | None = None) -> Dataset:
    """Run the ramp-and-hold excitation of the reference implementation through the twin and record it."""
    params = params or ArmParams()
    commands = ramp_and_hold_steps(params)
    arm = SimArm(params, effects, seed=seed)
    arm.reset(seed)
    y = np.empty_like(commands)
    for k in progress(range(len(commands)), desc="forward kinematics", unit="sample"):
        y[k] = arm.step(commands[k]).tip_mm
    branches = {str(b): n for b, n in arm.branch_counts.items()}
    if arm.branch_counts.get(FKBranch.LINEAR, 0):
        log.info("%d of %d samples had no static solution and used the linear fallback",
                 arm.branch_counts[FKBranch.LINEAR], len(commands))
    meta = {
        "format": FORMAT,
        "seed": seed,
        "version": shared.__version__,
        "rate_hz": RAMP_HOLD_RATE_HZ,
        "excitation": "ramp-and-hold (the reference implementation's breakpoints)",
        "arm": params.model_dump(mode="json"),
        "effects": (effects or NonIdealEffects()).model_dump(mode="json"),
        "fk_branches": branches,
    }
    return Dataset(commands, y, meta)
