"""`etdeepc evaluate`, `compare` and `tune-threshold`: closed-loop episodes of the twin."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from services.cli.options import (
    PLOT_SUFFIXES,
    add_controller_options,
    check_reward_rho,
    controller_from_args,
    emit_json,
    key_values,
    non_negative_float,
    output_file,
    parse_seeds,
    seed_arg,
)
from services.cli.plots import plot_episodes
from shared.arm.params import ArmParams
from shared.controller import Controller
from shared.dataset import is_dataset_file
from shared.episode import EpisodeLog, twin_episode
from shared.errors import InputError
from shared.metrics import RMSE_WINDOW, rmse_window
from shared.policy_spec import parse_policy
from shared.progress import progress
from shared.provenance import provenance
from shared.reference_files import by_name
from shared.references import EPISODE_STEPS
from shared.trigger.tuning import check_target_rate, tune_threshold

log = logging.getLogger(__name__)

REPORTED = ("rmse_mm", "rmse_full_mm", "trigger_rate", "decision_time_s", "return", "steps")


def add_episode_options(parser: argparse.ArgumentParser) -> None:
    """--reference, --steps, --rho."""
    parser.add_argument("--reference", default="circle",
                        help="circle | multistep | file:<path.csv> with header x_mm,y_mm,z_mm, one row per step "
                             "(default circle)")
    parser.add_argument("--steps", type=int, default=None,
                        help="episode length for circle/multistep (default 200; a file sets its own)")
    parser.add_argument("--rho", type=float, default=0.5,
                        help="trigger penalty of the reported return (default 0.5, whatever rho a policy was "
                             "trained for)")


def _reference(args: argparse.Namespace) -> np.ndarray:
    steps = EPISODE_STEPS if args.steps is None else args.steps
    if steps < 1:
        raise InputError("steps", f"must be >= 1, got {steps}")
    check_reward_rho(args.rho)
    reference = by_name(args.reference, ArmParams(), steps)
    if args.steps is not None and args.reference.startswith("file:") and args.steps != len(reference):
        log.warning("--steps %d ignored: the episode follows the %d rows of %s", args.steps, len(reference),
                    args.reference[len("file:"):])
    return reference


def warn_if_shorter_than_the_rmse_window(steps: int) -> None:
    """Say that an episode's rmse_mm includes its start transient (it is over all of its steps)."""
    if steps < RMSE_WINDOW:
        log.warning("the episode has %d steps, fewer than the %d-step RMSE window: rmse_mm covers all of them, "
                    "start transient included", steps, RMSE_WINDOW)


def warn_if_trained_on_other_data(spec: str, controller: Controller) -> None:
    """Say when the policy file ``spec`` was trained against the controller of another data set
    (its observations come from another model's plans); files that do not record it pass."""
    if not spec.endswith(".zip"):
        return
    from shared.rl.policy_io import read_meta

    trained, here = read_meta(Path(spec)).get("data_seed"), controller.dataset.meta.get("seed")
    if trained is not None and here is not None and trained != here:
        log.warning("%s was trained on the data set of seed %s; this controller is built from seed %s's "
                    "(--data-seed %s evaluates it as trained)", spec, trained, here, trained)


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Run one policy on one reference and report the metrics of :mod:`shared.metrics`."""
    policy = parse_policy(args.policy)
    reference = _reference(args)
    plot = args.plot and output_file(args.plot, "plot", PLOT_SUFFIXES)
    save = args.save and output_file(args.save, "save", (".npz",))
    if save and is_dataset_file(save):  # an episode log written over it would lose the data set
        read_here = args.dataset is not None and save.resolve() == Path(args.dataset).resolve()
        raise InputError("save", f"{save} is a data set{' (the --dataset of this run)' if read_here else ''}; "
                                 "choose another file for the episode log")
    controller = controller_from_args(args)
    warn_if_trained_on_other_data(args.policy, controller)
    run = twin_episode(controller, policy, reference, args.seed, args.rho, show_progress=True)
    metrics = run.metrics()
    warn_if_shorter_than_the_rmse_window(metrics["steps"])
    record = {key: metrics[key] for key in REPORTED} | {
        "solves": metrics["solves"], "solve_failures": metrics["solve_failures"], "policy": policy.name,
        "reference": args.reference, "seed": args.seed, "backend": controller.solver.name,
        "rank": controller.model.r, "rho": args.rho, "rmse_window_steps": rmse_window(metrics["steps"]),
        "dataset": None if args.dataset is None else str(args.dataset),
        "data_seed": controller.dataset.meta.get("seed"),
    }
    made_by = provenance(seed=args.seed)
    if plot:
        record["plot"] = str(plot_episodes({policy.name: run}, plot,
                                           f"{policy.name} on {args.reference} (seed {args.seed})"))
    if save:
        with save.open("wb") as handle:  # exactly the file named (np.savez would add .npz to another name)
            np.savez(handle, **run.arrays(), record=json.dumps(record | {"provenance": made_by}))
        record["log"] = str(save)
    for key in REPORTED:
        log.info("%-16s %s", key, f"{record[key]:.6g}" if isinstance(record[key], float) else record[key])
    if args.json:
        emit_json(record | {"provenance": made_by})
    else:
        print(key_values(record, REPORTED))
    return 0


def _table(rows: dict[str, list[dict]]) -> str:
    head = f"{'policy':<22}{'trigger %':>14}{'RMSE mm':>20}{'RMSE full mm':>20}{'return':>20}{'time s':>18}"
    lines = [head, "-" * len(head)]
    for name, runs in rows.items():
        def stat(key: str, scale: float = 1.0, fmt: str = ".3f", runs: list[dict] = runs) -> str:
            values = np.array([r[key] for r in runs]) * scale
            return f"{values.mean():{fmt}} +- {values.std():{fmt}}"
        lines.append(f"{name:<22}{stat('trigger_rate', 100, '.1f'):>14}{stat('rmse_mm'):>20}"
                     f"{stat('rmse_full_mm'):>20}{stat('return', 1, '.2f'):>20}{stat('decision_time_s', 1, '.4f'):>18}")
    return "\n".join(lines)


def cmd_compare(args: argparse.Namespace) -> int:
    """Periodic vs threshold vs learned triggers, mean +- std over seeds, with a plot."""
    seeds = parse_seeds(args.seeds)
    reference = _reference(args)
    specs = ["periodic", f"threshold:{args.threshold}", *args.policy]
    policies = [parse_policy(spec) for spec in specs]
    names = [policy.name for policy in policies]
    for spec, name in zip(specs, names, strict=True):
        if names.count(name) > 1:
            hint = ("copy or rename its file to tell them apart" if spec.endswith(".zip") else
                    "compare already has periodic and --threshold's rule; give --policy only policy files")
            raise InputError("policy", f"{spec} is named {name!r} like another policy of the comparison ({hint})")
    plot = args.plot and output_file(args.plot, "plot", PLOT_SUFFIXES)
    controller = controller_from_args(args)
    for spec in args.policy:
        warn_if_trained_on_other_data(spec, controller)
    rows: dict[str, list[dict]] = {}
    shown: dict[str, EpisodeLog] = {}
    for policy in progress(policies, desc="policies", unit="policy"):
        for seed in seeds:
            run = twin_episode(controller, policy, reference, seed, args.rho)
            rows.setdefault(policy.name, []).append(run.metrics())
            if seed == seeds[0]:
                shown[policy.name] = run
    print(f"{args.reference}, {len(seeds)} seeds, backend {controller.solver.name}, r = {controller.model.r}, "
          f"RMSE over the last {rmse_window(len(reference))} steps (full: all {len(reference)}), "
          f"return with rho = {args.rho}")
    print(_table(rows))
    record: dict[str, object] = {"reference": args.reference, "seeds": seeds, "rho": args.rho,
                                 "policies": {name: runs for name, runs in rows.items()}}
    if plot:
        record["plot"] = str(plot_episodes(shown, plot, f"{args.reference}: seed {seeds[0]}"))
        print(f"plot: {record['plot']}")
    if args.json:
        emit_json(record | {"provenance": provenance(seeds=seeds)})
    return 0


def cmd_tune_threshold(args: argparse.Namespace) -> int:
    """Find the threshold whose mean trigger rate matches --target-rate (the paper's fair baseline)."""
    seeds = parse_seeds(args.seeds)
    reference = _reference(args)
    check_target_rate(args.target_rate)
    controller = controller_from_args(args)
    result = tune_threshold(controller, args.target_rate, reference, seeds)
    if abs(result["trigger_rate"] - args.target_rate) > 0.02:
        log.warning("trigger rate %.3f is as close to the target %.3f as a threshold gets: the supervisor forces "
                    "a solve when a plan runs out, which bounds the rate from below", result["trigger_rate"],
                    args.target_rate)
    print(f"threshold {result['threshold_mm']:.4f} mm -> trigger rate {result['trigger_rate']:.3f} "
          f"(target {args.target_rate}), RMSE {result['rmse_mm']:.4f} mm over seeds {seeds}")
    if args.json:
        emit_json(result | {"reference": args.reference, "seeds": seeds, "provenance": provenance(seeds=seeds)})
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the three subcommands."""
    p = sub.add_parser("evaluate", help="run one trigger policy in closed loop on the twin",
                       description=cmd_evaluate.__doc__)
    p.add_argument("--policy", default="periodic", help="periodic (default) | threshold:<mm> | <policy file .zip>")
    add_episode_options(p)
    p.add_argument("--seed", type=seed_arg, default=0, help="measurement-noise seed of the episode (default 0)")
    p.add_argument("--plot", type=Path, default=None, help="write a tracking plot here (.png, .pdf or .svg)")
    p.add_argument("--save", type=Path, default=None,
                   help="write the per-step log here (.npz, with the metrics and provenance as `record`)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object on the last line")
    add_controller_options(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("compare", help="periodic vs threshold vs learned triggers over several seeds",
                       description=cmd_compare.__doc__)
    p.add_argument("--policy", action="append", default=[], help="extra policy (repeatable): a policy file")
    p.add_argument("--threshold", type=non_negative_float, default=0.235,
                   help="threshold of the baseline in mm (default 0.235)")
    p.add_argument("--seeds", default="0-4", help="seeds, e.g. 0-4 or 0,2,5 (default 0-4)")
    add_episode_options(p)
    p.add_argument("--plot", type=Path, default=None, help="write the comparison plot here (.png, .pdf or .svg)")
    p.add_argument("--json", action="store_true", help="print all metrics as JSON on the last line")
    add_controller_options(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("tune-threshold", help="bisection for the threshold that gives a target trigger rate",
                       description=cmd_tune_threshold.__doc__)
    p.add_argument("--target-rate", type=float, required=True, help="wanted mean trigger rate in (0, 1]")
    p.add_argument("--seeds", default="0-4", help="seeds to average over (default 0-4)")
    add_episode_options(p)
    p.add_argument("--json", action="store_true", help="print the result as JSON on the last line")
    add_controller_options(p)
    p.set_defaults(func=cmd_tune_threshold)
