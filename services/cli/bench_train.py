"""`etdeepc bench train`: speed of one training run and where its wall time goes.

Measured parts: the environment alone (random actions, no SB3), one policy forward as SB3's
rollout calls it (lean vs SB3's own), and a whole run through :func:`run_training` split into
env steps, policy/SB3 rollout overhead, updates and validation. ``--ablation`` repeats a short
run with SB3's own rollout forward and with two torch threads, to show what each fix buys.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch as th
from tqdm import tqdm

from shared.controller import default_controller
from shared.rl.agents import hyperparameters, make_model
from shared.rl.callbacks import Timings
from shared.rl.env import SoftArmTriggerEnv
from shared.rl.training import TrainConfig, run_training

REFERENCE_STEPS = 50_000


def env_steps_per_s(steps: int = 2000, seed: int = 0) -> float:
    """Steps per second of the bare environment under a random trigger."""
    env = SoftArmTriggerEnv({"rho": 1.0}, controller=default_controller())
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        if env.step(int(rng.random() < 0.5))[3]:
            env.reset()
    return steps / (time.perf_counter() - start)


def forward_us(fast_rollout: bool, calls: int = 2000) -> float:
    """Median microseconds of one rollout forward (a batch of one observation)."""
    env = SoftArmTriggerEnv({"rho": 1.0}, controller=default_controller())
    policy = make_model(env, hyperparameters("ppo", {"fast_rollout": fast_rollout}), seed=0).policy
    obs = th.zeros((1, 6))
    times = []
    with th.no_grad():
        for _ in range(calls):
            start = time.perf_counter()
            policy(obs)
            times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e6)


def timed_run(config: TrainConfig) -> tuple[float, int, dict]:
    """(steps per second, steps run, time breakdown) of one run in a scratch directory (SB3 runs
    whole 200-step rollouts, so the steps run can exceed ``config.steps``)."""
    timings = Timings()
    with tempfile.TemporaryDirectory() as scratch, \
            tqdm(total=config.steps, desc=f"bench {config.algo}", unit="step", disable=not sys.stderr.isatty(),
                 leave=False, dynamic_ncols=True) as bar:
        run_training(config, Path(scratch), on_progress=lambda done, _total: bar.update(done - bar.n),
                     timings=timings)
    return timings.env_steps / timings.total_s, timings.env_steps, timings.summary()


def bench_train(algo: str = "ppo", steps: int = REFERENCE_STEPS, rho: float = 1.0, seed: int = 0,
                ablation_steps: int = 0) -> dict:
    """The JSON record of `etdeepc bench train` (see the module docstring)."""
    default_controller()  # data collection is set-up, not training
    record: dict = {"algo": algo, "steps": steps, "rho": rho, "seed": seed,
                    "env_only_steps_per_s": env_steps_per_s(),
                    "rollout_forward_us": {"lean": forward_us(True), "sb3": forward_us(False)}}
    rate, run, breakdown = timed_run(TrainConfig(algo=algo, rho=rho, seed=seed, steps=steps))
    record |= {"steps_run": run, "steps_per_s": rate, "seconds_for_50k": REFERENCE_STEPS / rate,
               "breakdown": breakdown, "seconds_for_50k_is_extrapolated": run != REFERENCE_STEPS}
    if ablation_steps:
        variants = {"as_run": {}, "sb3_rollout_forward": {"hyper": {"fast_rollout": False}},
                    "two_torch_threads": {"torch_threads": 2}}
        if algo == "dqn":
            del variants["sb3_rollout_forward"]
        record["ablation_steps_per_s"] = {
            name: timed_run(TrainConfig(algo=algo, rho=rho, seed=seed, steps=ablation_steps, **extra))[0]
            for name, extra in variants.items()}
    return record
