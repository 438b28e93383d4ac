"""Shared fixtures: the paper's data set and controller, built once per test session."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from shared.arm.params import ArmParams
from shared.controller import Controller, build_controller
from shared.dataset import Dataset, collect
from shared.deepc.config import DeePCConfig

DATA = Path(__file__).parent / "data"

# The suite runs on the defaults whatever the calling shell has set: services read their settings
# from ETDEEPC_* variables, and Zenoh sizes its thread pools from ZENOH_RUNTIME.
for _name in [name for name in os.environ if name.startswith("ETDEEPC_") or name == "ZENOH_RUNTIME"]:
    del os.environ[_name]
# A shell that starts the suite in the background leaves SIGINT ignored, and children inherit that:
# an `etdeepc up` under test would never see the Ctrl-C the tests send it.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def params() -> ArmParams:
    return ArmParams()


@pytest.fixture(scope="session")
def dataset(params: ArmParams) -> Dataset:
    """The ramp-and-hold data set of the paper, seed 0 (1200 samples)."""
    return collect(params, seed=0)


@pytest.fixture(scope="session")
def controller(dataset: Dataset) -> Controller:
    """Paper-size controller (T = 1200, T_ini = 20, N = 25, r = 270), fast backend."""
    return build_controller(dataset, DeePCConfig(), "fast")


@pytest.fixture(scope="session")
def small_config() -> DeePCConfig:
    """A small problem (T_ini = 4, N = 8, r = 60) on which clarabel is quick enough for closed loops."""
    return DeePCConfig(t_ini=4, horizon=8, rank=60)


@pytest.fixture(scope="session")
def small_dataset(dataset: Dataset) -> Dataset:
    """The first 400 samples of the paper's data set."""
    return Dataset(dataset.u_steps[:400], dataset.y_mm[:400], dict(dataset.meta))
