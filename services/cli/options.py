"""Argument helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np

from shared.arm.params import ArmParams
from shared.controller import Controller, build_controller, load_dataset
from shared.deepc.config import DeePCConfig, checked_rank
from shared.deepc.solvers import BACKENDS
from shared.errors import InputError
from shared.limits import MAX_RHO, MAX_WAIT_S

MAX_SEEDS = 10_000
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def parse_seeds(text: str, field: str = "seeds") -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,3,7"`` -> [0, 3, 7] (seeds are >= 0, at most 10,000)."""
    seeds: list[int] = []
    for part in text.split(","):
        try:
            lo, hi = (int(end) for end in part.split("-", 1)) if "-" in part.strip()[1:] else (int(part),) * 2
        except ValueError:
            raise InputError(field, f"{text!r} is not a list like 0-4 or 0,1,2") from None
        if hi < lo:
            raise InputError(field, f"the range {part.strip()} runs backwards")
        if hi - lo >= MAX_SEEDS:
            raise InputError(field, f"the range {part.strip()} holds more than {MAX_SEEDS} seeds")
        seeds.extend(range(lo, hi + 1))
    if not seeds:
        raise InputError(field, "no seeds given")
    if min(seeds) < 0:
        raise InputError(field, f"seeds are >= 0, got {min(seeds)}")
    if len(set(seeds)) < len(seeds):
        twice = sorted({s for s in seeds if seeds.count(s) > 1})
        raise InputError(field, f"seed(s) {', '.join(map(str, twice))} given twice: each would count twice in the mean")
    return seeds


def seed_arg(text: str) -> int:
    """argparse type of a noise or training seed: an integer >= 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type of a count: an integer >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse type of a rate, duration or timeout: a number in (0, MAX_WAIT_S]."""
    value = float(text)
    if not (math.isfinite(value) and 0 < value <= MAX_WAIT_S):
        raise argparse.ArgumentTypeError(f"must be a number > 0 and <= {MAX_WAIT_S:g}, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """argparse type of a wait that may be none: a number in [0, MAX_WAIT_S]."""
    value = float(text)
    if not (math.isfinite(value) and 0 <= value <= MAX_WAIT_S):
        raise argparse.ArgumentTypeError(f"must be a number >= 0 and <= {MAX_WAIT_S:g}, got {text}")
    return value


def check_reward_rho(value: float, field: str = "rho") -> float:
    """rho of a reported return: finite, >= 0 (0: tracking only) and <= MAX_RHO."""
    if not math.isfinite(value) or not 0 <= value <= MAX_RHO:
        raise InputError(field, f"must be a number in [0, {MAX_RHO:g}], got {value}")
    return value


def output_file(path: Path, field: str, suffixes: tuple[str, ...]) -> Path:
    """Check, before any work, that ``path`` can be written as a file of one of ``suffixes``
    (creating its directory); raises :class:`InputError` naming ``field`` otherwise."""
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise InputError(field, f"{path}: the file name must end in {' or '.join(suffixes)}")
    if path.is_dir():
        raise InputError(field, f"{path} is a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(field, f"cannot create the directory {path.parent} ({exc.strerror})") from None
    try:
        tempfile.TemporaryFile(dir=path.parent).close()
    except OSError as exc:
        raise InputError(field, f"{path}: cannot write in {path.parent} ({exc.strerror or exc})") from None
    return path


def output_dir(path: Path | str, field: str) -> Path:
    """``path`` as a directory to write into, created and checked before any work: a file there,
    or a directory that cannot be created or written, is an :class:`InputError` naming ``field``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(field, f"{path} is a file, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError as exc:
        raise InputError(field, f"{path}: cannot write there ({exc.strerror or exc})") from None
    return path


def check_data_source(dataset: Path | None, data_seed: int | None) -> None:
    """A data set file brings its own noise seed: ``--data-seed`` beside ``--dataset`` is refused, not ignored."""
    if dataset is not None and data_seed is not None:
        raise InputError("data_seed", f"{dataset} was collected with its own noise seed; drop --data-seed")


def add_controller_options(parser: argparse.ArgumentParser, backend: bool = True) -> None:
    """--dataset, --data-seed, --rank and (optionally) --backend."""
    group = parser.add_argument_group("controller")
    group.add_argument("--dataset", type=Path, default=None,
                       help="data set file from `etdeepc collect` (default: collect the ramp-and-hold data now)")
    group.add_argument("--data-seed", type=seed_arg, default=None,
                       help="noise seed of the collected data set (default 0; not with --dataset)")
    group.add_argument("--rank", default="full", help="SVD truncation r, or 'full' for the numerical rank")
    if backend:
        group.add_argument("--backend", choices=BACKENDS, default="fast", help="QP solver backend (default fast)")


def deepc_config(args: argparse.Namespace) -> DeePCConfig:
    """The controller tuning of the paper with the command line's --rank."""
    try:
        rank = checked_rank(args.rank)
    except ValueError as exc:
        raise InputError("rank", str(exc)) from None
    return DeePCConfig(rank=rank)


def controller_from_args(args: argparse.Namespace, backend: str | None = None) -> Controller:
    """Load or collect the data set and build the controller the options describe (see
    :func:`check_data_source`)."""
    check_data_source(args.dataset, args.data_seed)
    config = deepc_config(args)  # a bad --rank is named before seconds of data collection
    dataset = load_dataset(args.dataset, args.data_seed or 0, ArmParams())
    return build_controller(dataset, config, backend or getattr(args, "backend", "fast"))


def emit_json(record: dict) -> None:
    """Print ``record`` as one JSON line (the last stdout line of a --json command); a non-finite
    number becomes null (JSON has no NaN)."""
    print(json.dumps(_finite(record), default=_jsonable, sort_keys=False, allow_nan=False), flush=True)


def key_values(record: dict, keys: tuple[str, ...]) -> str:
    """``key=value`` of each of ``keys`` on one line, floats to 4 significant digits (a command's summary line)."""
    return " ".join(f"{k}={record[k]:.4g}" if isinstance(record[k], float) else f"{k}={record[k]}" for k in keys)


def _finite(value: object) -> object:
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(item) for item in value]
    if isinstance(value, np.ndarray):
        return _finite(value.tolist())
    return value


def _jsonable(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
