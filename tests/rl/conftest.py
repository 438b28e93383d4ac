"""Fixtures of the RL tests: one torch thread, a small controller for quick training runs."""

from __future__ import annotations

import pytest
import torch as th

from shared.controller import Controller, build_controller
from shared.dataset import Dataset
from shared.deepc.config import DeePCConfig


@pytest.fixture(scope="session", autouse=True)
def _one_torch_thread() -> None:
    th.set_num_threads(1)


@pytest.fixture(scope="session")
def small_controller(small_dataset: Dataset, small_config: DeePCConfig) -> Controller:
    """T = 400, T_ini = 4, N = 8, r = 60: forced solves every 8 steps, quick to learn on."""
    return build_controller(small_dataset, small_config, "fast")
