"""`etdeepc train`: one RL trigger run (DQN, A2C or PPO) on the twin."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from tqdm import tqdm

from services.cli.options import output_dir, seed_arg
from shared.errors import InputError
from shared.limits import MAX_RHO
from shared.rl.config import check_algo, validated

log = logging.getLogger(__name__)


def check_rho(rho: float) -> float:
    """``rho`` when it is a number in (0, MAX_RHO], else a one-line :class:`InputError`."""
    if not 0 < rho <= MAX_RHO:
        raise InputError("rho", f"must be a number in (0, {MAX_RHO:g}], got {rho}")
    return rho


def config_from_args(args: argparse.Namespace):
    """The :class:`TrainConfig` the options describe (bad values -> one-line InputError)."""
    from shared.rl.training import TrainConfig

    hyper = {}
    if args.hyper:
        try:
            hyper = json.loads(args.hyper)
        except json.JSONDecodeError as exc:
            raise InputError("hyper", f"not a JSON object ({exc.msg})") from None
    fields = {"algo": check_algo(args.algo), "rho": check_rho(args.rho), "seed": args.seed, "steps": args.steps,
              "reference": {"kind": args.reference},
              "randomisation": {"enabled": args.randomise}, "normalisation": {"enabled": args.normalise},
              "selection": args.selection, "hyper": hyper, "data_seed": args.data_seed}
    config = validated(TrainConfig, fields)
    from shared.rl.agents import hyperparameters

    hyperparameters(config.algo, config.hyper)  # names a misspelt override before any work
    return config


def check_out_dir(out: Path) -> Path:
    """``out`` when it can take a new run: not a file, and holding no run already (which a new run
    would overwrite file by file, leaving a mix)."""
    out = output_dir(out, "out")
    if (out / "config.json").exists() or (out / "policy.zip").exists():
        raise InputError("out", f"{out} already holds a run; choose a new directory or remove it")
    return out


def cmd_train(args: argparse.Namespace) -> int:
    """Train a trigger policy; writes policy.zip, final.zip, curve.csv and config.json into --out."""
    config = config_from_args(args)
    check_out_dir(args.out)
    from shared.rl.training import run_training

    bars: list[tqdm] = []  # opened at the first step, after the data set is collected: its rate is training's

    def on_progress(done: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, desc=f"{config.algo} rho={config.rho:g} seed={config.seed}", unit="step",
                             disable=not sys.stderr.isatty(), dynamic_ncols=True))
        bars[0].update(done - bars[0].n)

    try:
        policy = run_training(config, args.out, on_progress)
    finally:
        for bar in bars:
            bar.close()
    record = json.loads((Path(args.out) / "config.json").read_text())
    if record["steps_run"] != config.steps:  # PPO and A2C learn from whole rollouts
        log.warning("%d steps run, not the %d asked for: %s collects rollouts of %d steps", record["steps_run"],
                    config.steps, config.algo, record["hyperparameters"].get("n_steps"))
    selected = record["selected"]
    print(f"policy {policy} (checkpoint: {selected.get('episode', 'final')}); curve {Path(args.out) / 'curve.csv'}; "
          f"{record['timings']['total_s']:.1f} s")
    return 0


def add_train_options(p: argparse.ArgumentParser) -> None:
    """Options of one run (shared with `sweep`, which takes lists of algos/rhos/seeds instead)."""
    p.add_argument("--steps", type=int, default=50_000, help="environment steps per run (default 50000)")
    p.add_argument("--reference", default="circle",
                   help="training reference: circle (default) | multistep | curriculum")
    p.add_argument("--randomise", action="store_true", help="domain randomisation over the twin's non-ideal effects")
    p.add_argument("--normalise", action="store_true",
                   help="calibrated observation/reward scaling (off to reproduce Table I; see docs/rl.md)")
    p.add_argument("--selection", default="validation",
                   help="checkpoint: validation (the default: best on the validation circles, never the test "
                        "circle) | last")
    p.add_argument("--data-seed", type=seed_arg, default=0, help="noise seed of the ramp-and-hold data set (default 0)")


def register(sub: argparse._SubParsersAction) -> None:
    """Add `train`."""
    p = sub.add_parser("train", help="train an RL trigger policy (DQN, A2C or PPO)", description=cmd_train.__doc__)
    p.add_argument("--algo", required=True, help="dqn | a2c | ppo")
    p.add_argument("--rho", type=float, required=True, help="price of one solve in the reward (> 0)")
    p.add_argument("--seed", type=seed_arg, default=0, help="seed of the run (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--hyper", default=None, help='JSON overrides of the algorithm settings, e.g. \'{"gamma": 0.99}\'')
    add_train_options(p)
    p.set_defaults(func=cmd_train)
