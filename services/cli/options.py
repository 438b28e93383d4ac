"""Argument helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from shared.arm.params import ArmParams
from shared.controller import Controller, build_controller, load_dataset
from shared.deepc.config import DeePCConfig
from shared.deepc.solvers import BACKENDS
from shared.errors import InputError


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,3,7"`` -> [0, 3, 7]."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part.strip()[1:]:
                lo, hi = part.split("-", 1)
                seeds.extend(range(int(lo), int(hi) + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise InputError("seeds", f"{text!r} is not a list like 0-4 or 0,1,2") from None
    if not seeds:
        raise InputError("seeds", "no seeds given")
    return seeds


def add_controller_options(parser: argparse.ArgumentParser, backend: bool = True) -> None:
    """--dataset, --data-seed, --rank and (optionally) --backend."""
    group = parser.add_argument_group("controller")
    group.add_argument("--dataset", type=Path, default=None,
                       help="data set file from `etdeepc collect` (default: collect the ramp-and-hold data now)")
    group.add_argument("--data-seed", type=int, default=0, help="noise seed of the collected data set (default 0)")
    group.add_argument("--rank", default="full", help="SVD truncation r, or 'full' for the numerical rank")
    if backend:
        group.add_argument("--backend", choices=BACKENDS, default="fast", help="QP solver backend (default fast)")


def deepc_config(args: argparse.Namespace) -> DeePCConfig:
    """The controller tuning of the paper with the command line's --rank."""
    rank = args.rank
    if rank != "full":
        try:
            rank = int(rank)
        except ValueError:
            raise InputError("rank", f"{rank!r} is neither an integer nor 'full'") from None
        if rank < 1:
            raise InputError("rank", f"must be >= 1, got {rank}")
    return DeePCConfig(rank=rank)


def controller_from_args(args: argparse.Namespace, backend: str | None = None) -> Controller:
    """Load or collect the data set and build the controller the options describe."""
    dataset = load_dataset(args.dataset, args.data_seed, ArmParams())
    return build_controller(dataset, deepc_config(args), backend or getattr(args, "backend", "fast"))


def emit_json(record: dict) -> None:
    """Print ``record`` as one JSON line (the last stdout line of a --json command)."""
    print(json.dumps(record, default=_jsonable, sort_keys=False), flush=True)


def _jsonable(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
