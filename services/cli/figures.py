"""`etdeepc figures`: the RL figures from trained runs (a sweep's ``runs/`` or the committed ``models/``).

Writes into ``--out``: ``fig3_rho_effect.png`` (error and triggers per rho on the circle),
``fig4_multistep.png`` (the unseen multi-step in bending angle and direction, with triggers),
``training_curves.png``, ``path3d.png`` (periodic, PPO and threshold against the circle) and
``learned_vs_threshold.png`` (PPO and the threshold tuned to its trigger rate), plus
``figures.json`` with the numbers shown and the provenance. The set is drawn aside first and
replaces an earlier call's figures only once all of it is drawn: an interrupted call leaves the
old set as it was.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shutil
from pathlib import Path

import numpy as np

from services.cli import rl_plots
from services.cli.options import output_dir, parse_seeds, seed_arg
from shared.arm.params import ArmParams
from shared.episode import twin_episode
from shared.errors import InputError
from shared.files import write_text_atomically
from shared.provenance import provenance
from shared.references import circle, multistep
from shared.trigger.policies import PeriodicPolicy, ThresholdPolicy
from shared.trigger.tuning import tune_threshold

log = logging.getLogger(__name__)

STAGE = ".figures.part"  # the directory in --out where a call draws its set before it replaces the last
RUN_NAME = re.compile(r"^(dqn|a2c|ppo)_rho([0-9.]+)_seed(\d+)$")


def discover(runs: Path) -> dict[tuple[str, float, int], Path]:
    """Run directories under ``runs`` by (algo, rho, seed)."""
    found = {}
    for directory in sorted(runs.glob("*_rho*_seed*")) if runs.is_dir() else []:
        match = RUN_NAME.match(directory.name)
        if match and (directory / "policy.zip").is_file():
            found[(match[1], float(match[2]), int(match[3]))] = directory
    return found


def _source(args: argparse.Namespace) -> dict[tuple[str, float, int], Path]:
    if args.runs is not None and not args.runs.is_dir():
        raise InputError("runs", f"{args.runs}: no such directory")
    for candidate in [args.runs] if args.runs else [args.out / "runs", Path("models")]:
        found = discover(candidate)
        if any(key[0] == "ppo" and key[2] == args.seed for key in found):
            return found
    where = args.runs or f"{args.out / 'runs'} or models"
    raise InputError("runs", f"no PPO run with seed {args.seed} in {where} (train with `etdeepc train` or `sweep`)")


def cmd_figures(args: argparse.Namespace) -> int:
    """Write the RL figures (see the module docstring) from PPO runs and all training curves."""
    runs = _source(args)
    seeds = parse_seeds(args.eval_seeds, "eval_seeds")
    rhos = sorted(rho for algo, rho, seed in runs if algo == "ppo" and seed == args.seed)
    if args.compare_rho is not None and args.compare_rho not in rhos:  # before any work
        raise InputError("compare_rho", f"no PPO run with rho={args.compare_rho:g} (have {rhos})")
    curves = _training_curves(runs)  # every input is read before the episodes run
    _check_data_seed(runs, args.data_seed)
    out = output_dir(args.out, "out")
    stage = out / STAGE
    shutil.rmtree(stage, ignore_errors=True)  # a set an earlier, interrupted call left half drawn
    stage.mkdir()
    try:
        summary, record = _draw(args, runs, curves, seeds, stage)
        # the whole set is drawn: only now does it replace the figures of an earlier call
        record["figures"] = [str(path.replace(out / path.name)) for path in record["figures"]]
        if not curves:  # not drawn this time: an earlier set's would pass for this one's
            (out / "training_curves.png").unlink(missing_ok=True)
        write_text_atomically(out / "figures.json", json.dumps(record, indent=2) + "\n")
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    for name, stats in summary.items():
        print(f"{name:<24} trigger {100 * stats['trigger_rate'][0]:5.1f} %  RMSE {stats['rmse_mm'][0]:.4f} "
              f"+- {stats['rmse_mm'][1]:.4f} mm  (noise seeds {seeds})")
    print("\n".join(record["figures"]))
    return 0


def _draw(args: argparse.Namespace, runs: dict[tuple[str, float, int], Path], curves: dict, seeds: list[int],
          into: Path) -> tuple[dict, dict]:
    """Run the episodes and draw every figure into ``into``; returns (the equal-rate summary, the
    record of figures.json with the figures' paths there)."""
    from shared.controller import default_controller
    from shared.rl.policy_io import load_policy

    controller = default_controller(args.data_seed)
    params = ArmParams()
    ppo = {rho: load_policy(d / "policy.zip") for (algo, rho, seed), d in sorted(runs.items())
           if algo == "ppo" and seed == args.seed}
    written = []
    for name, reference, plot in (("fig3_rho_effect.png", circle(params), rl_plots.rho_effect),
                                  ("fig4_multistep.png", multistep(params), rl_plots.multistep_poses)):
        logs = {f"PPO rho={rho:g}": twin_episode(controller, policy, reference, args.seed, rho)
                for rho, policy in ppo.items()}
        written.append(plot(logs, into / name, f"PPO-based RL-ET-DeePC, {name[5:-4].replace('_', ' ')} "
                                               f"(noise seed {args.seed})"))
    if curves:
        written.append(rl_plots.training_curves(curves, into / "training_curves.png"))
    else:
        log.warning("none of the runs has a training curve (curve.csv): training_curves.png is not drawn")
    rho = args.compare_rho if args.compare_rho is not None else max(ppo)
    reference = circle(params)
    learned = [twin_episode(controller, ppo[rho], reference, s, rho).metrics() for s in seeds]
    rate = float(np.mean([m["trigger_rate"] for m in learned]))
    tuned = tune_threshold(controller, rate, reference, seeds)
    threshold = ThresholdPolicy(tuned["threshold_mm"])
    matched = [twin_episode(controller, threshold, reference, s, rho).metrics() for s in seeds]
    summary = {f"PPO rho={rho:g}": _mean_std(learned), f"threshold {tuned['threshold_mm']:.3f} mm": _mean_std(matched)}
    logs = {name: twin_episode(controller, policy, reference, args.seed, rho)
            for name, policy in ((f"PPO rho={rho:g}", ppo[rho]), (f"threshold {tuned['threshold_mm']:.3f} mm",
                                                                    threshold))}
    title = f"equal trigger rate ({100 * rate:.1f} % vs {100 * tuned['trigger_rate']:.1f} %)"
    written.append(rl_plots.equal_rate(logs, {k: v["rmse_mm"] for k, v in summary.items()},
                                       into / "learned_vs_threshold.png", title))
    logs = {"periodic": twin_episode(controller, PeriodicPolicy(), reference, args.seed, rho)} | logs
    written.append(rl_plots.path_3d(logs, into / "path3d.png", f"circle, noise seed {args.seed}"))
    record = {"figures": written, "equal_rate": summary, "eval_seeds": seeds,
              "threshold_mm": tuned["threshold_mm"], "runs": sorted(str(d) for d in runs.values()),
              "provenance": provenance(seed=args.seed)}
    return summary, record


def _check_data_seed(runs: dict[tuple[str, float, int], Path], data_seed: int) -> None:
    """Refuse runs trained on another data set than the one the figures' episodes would use."""
    for directory in runs.values():
        try:
            trained = json.loads((directory / "config.json").read_text())["config"]["data_seed"]
        except (OSError, ValueError, KeyError, TypeError):
            continue  # a run without its record: nothing to compare
        if trained != data_seed:
            raise InputError("data_seed", f"{directory} was trained on the data set of seed {trained}, the figures "
                                          f"would run on seed {data_seed}'s: pass --data-seed {trained}")


def _training_curves(runs: dict[tuple[str, float, int], Path]) -> dict[str, dict[float, list[dict]]]:
    """The runs' training curves per algorithm and rho; where runs of one rho differ in length (another
    --steps), only the longest are kept, and the others are named in a warning."""
    found: dict[str, dict[float, list[tuple[Path, dict]]]] = {}
    for (algo, rho, _), directory in sorted(runs.items()):
        if (path := directory / "curve.csv").is_file():
            found.setdefault(algo, {}).setdefault(rho, []).append((path, rl_plots.read_curve(path)))
    if missing := [str(d) for d in sorted(runs.values()) if not (d / "curve.csv").is_file()]:
        log.warning("no curve.csv in %s: left out of the training curves", ", ".join(missing))
    curves: dict[str, dict[float, list[dict]]] = {}
    for algo, by_rho in found.items():
        for rho, tables in by_rho.items():
            longest = max(len(curve["timesteps"]) for _, curve in tables)
            if shorter := [str(path) for path, curve in tables if len(curve["timesteps"]) < longest]:
                log.warning("%s rho=%g: %s end(s) before the other runs' %d episodes and are left out of the "
                            "training curves", algo, rho, ", ".join(shorter), longest)
            curves.setdefault(algo, {})[rho] = [curve for _, curve in tables if len(curve["timesteps"]) == longest]
    return curves


def _mean_std(runs: list[dict]) -> dict[str, list[float]]:
    return {k: [float(np.mean([r[k] for r in runs])), float(np.std([r[k] for r in runs]))]
            for k in ("trigger_rate", "rmse_mm", "return")}


def register(sub: argparse._SubParsersAction) -> None:
    """Add `figures`."""
    p = sub.add_parser("figures", help="RL figures (Figs. 3-4, curves, 3-D path, learned vs threshold)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("results"), help="output directory (default results)")
    p.add_argument("--runs", type=Path, default=None,
                   help="directory of <algo>_rho<R>_seed<S> runs (default <out>/runs, else models)")
    p.add_argument("--seed", type=seed_arg, default=0,
                   help="training seed of the PPO runs shown, and their noise seed (default 0)")
    p.add_argument("--compare-rho", type=float, default=None, help="rho of the equal-rate comparison (default largest)")
    p.add_argument("--eval-seeds", default="0-4", help="noise seeds of the equal-rate comparison (default 0-4)")
    p.add_argument("--data-seed", type=seed_arg, default=0, help="noise seed of the data set (default 0)")
    p.set_defaults(func=cmd_figures)
