"""`etdeepc sweep`: train and evaluate every (algorithm, rho, seed) cell in parallel -> Table I.

Cells run in ``--jobs`` worker processes (one torch thread each) and are resumable: a cell with
a ``result.json`` of the same configuration is skipped (see :mod:`shared.rl.sweep`); every
cell is checked before any work starts. The parent then adds periodic DeePC (fast and Clarabel
backends) and the threshold rule tuned to PPO's trigger rate at each rho, and writes
``table1.md``, ``table1.csv`` and ``table1.json`` into ``--out``, unless a task failed: then the
finished cells are kept and an earlier table is left as it was.
"""

from __future__ import annotations

import argparse
import atexit
import json
import logging
import math
import multiprocessing
import os
import signal
import sys
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path

from services.cli.options import output_dir, parse_seeds
from services.cli.processes import die_with, sigterm_interrupts
from services.cli.train import add_train_options, check_rho
from shared.errors import EtdeepcError, InputError
from shared.files import write_together
from shared.progress import progress_bar
from shared.provenance import provenance
from shared.rl.config import check_algo, validated

log = logging.getLogger(__name__)


def _worker_init(level: int, parent: int) -> None:
    import torch

    die_with(parent)  # a killed sweep leaves no worker training on (and racing a rerun for its cell)
    logging.basicConfig(level=level, format="%(levelname)s %(processName)s %(name)s: %(message)s", stream=sys.stderr)
    torch.set_num_threads(1)


def _cell_task(cell, sweep, out: Path) -> dict:
    """One cell in a worker. A stopping sweep's SIGTERM interrupts it as Ctrl-C does, so its run keeps
    what it reached (``interrupted.*``); the worker then exits rather than take another task."""
    from shared.rl.sweep import run_cell

    try:
        with sigterm_interrupts():
            return run_cell(cell, sweep, out)
    except KeyboardInterrupt:
        atexit._run_exitfuncs()  # what os._exit skips: the release of this process's semaphores among others
        os._exit(128 + signal.SIGINT)


def _cached(path: Path, **settings: object) -> dict | None:
    """A baseline file made with ``settings`` (each a key of the file), else None."""
    if not path.is_file():
        return None
    try:
        found = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError):
        found = None
    if not isinstance(found, dict):
        log.warning("%s is not a baseline file of etdeepc sweep (damaged?): computing it again", path)
        return None

    def same(key: str, value: object) -> bool:
        got = found.get(key)
        if isinstance(value, float) and isinstance(got, float):
            return math.isclose(got, value, rel_tol=1e-9)
        return got == value
    return found if all(same(key, value) for key, value in settings.items()) else None


def _periodic_task(seed: int, backend: str, data_seed: int, out: Path) -> dict:
    from shared.rl.sweep import periodic_baseline, write_json

    path = out / "baselines" / f"periodic_{backend}_seed{seed}.json"
    if (done := _cached(path, data_seed=data_seed)) is not None:
        return done
    result = periodic_baseline([seed], backend, data_seed) | {"data_seed": data_seed,
                                                             "provenance": provenance(seed=seed)}
    write_json(path, result)
    return result


def sweep_config(args: argparse.Namespace):
    """The :class:`SweepConfig` the options describe."""
    from shared.rl.sweep import SweepConfig

    for field in ("algos", "rhos"):  # as --seeds: an empty item is a typo, not a value to skip
        if any(not item.strip() for item in getattr(args, field).split(",")):
            raise InputError(field, f"{getattr(args, field)!r} has an empty item")
    algos = [check_algo(a.strip()) for a in args.algos.split(",")]
    try:
        rhos = [float(r) for r in args.rhos.split(",")]
    except ValueError:
        raise InputError("rhos", f"{args.rhos!r} is not a comma-separated list of numbers") from None
    rhos = [check_rho(r) for r in rhos]
    for field, values in (("algos", algos), ("rhos", rhos)):
        if len(set(values)) < len(values):
            raise InputError(field, f"{getattr(args, field)!r} names a value twice: its cells would count twice")
    labels = [f"{r:g}" for r in rhos]  # as the cells' directories and the baselines' files name them
    if clash := next((label for label in labels if labels.count(label) > 1), None):
        same = " and ".join(repr(r) for r, label in zip(rhos, labels, strict=True) if label == clash)
        raise InputError("rhos", f"{same} would share the files of rho{clash}; give values that differ in their "
                         "first 6 significant digits")
    train = {"reference": {"kind": args.reference}, "randomisation": {"enabled": args.randomise},
             "normalisation": {"enabled": args.normalise}, "selection": args.selection,
             "data_seed": args.data_seed}
    return validated(SweepConfig, {"algos": algos, "rhos": rhos, "seeds": parse_seeds(args.seeds), "steps": args.steps,
                                   "eval_seeds": parse_seeds(args.eval_seeds, "eval_seeds"), "train": train,
                                   "clarabel_algos": ["ppo"] if args.clarabel_seeds != "none" else []})


def _run_pool(sweep, out: Path, clarabel_seeds: list[int], jobs: int) -> tuple[list[dict], list[dict], list[str]]:
    from shared.rl.sweep import cells

    grid = cells(sweep)
    data_seed = sweep.train.get("data_seed", 0)
    results, periodic, failures = [], [], []
    context = multiprocessing.get_context("spawn")
    level = logging.getLogger().getEffectiveLevel()
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_worker_init,
                             initargs=(level, os.getpid())) as pool:
        futures: dict[Future, str] = {pool.submit(_cell_task, cell, sweep, out): cell.name for cell in grid}
        for seed in clarabel_seeds:
            futures[pool.submit(_periodic_task, seed, "clarabel", data_seed, out)] = f"periodic_clarabel_seed{seed}"
        try:
            with progress_bar(len(futures), "sweep", "task") as bar:
                for future in as_completed(futures):
                    name = futures[future]
                    try:
                        result = future.result()
                    except Exception as exc:  # a failed cell must not stop the others
                        log.error("%s failed: %s: %s", name, type(exc).__name__, exc)
                        failures.append(name)
                    else:
                        (periodic if name.startswith("periodic") else results).append(result)
                        log.info("%s %s", name, "skipped (done)" if result.get("skipped") else "done")
                    bar.update()
        except BaseException:  # Ctrl-C or SIGTERM: leaving the pool would wait for every queued cell
            _stop_pool(pool)
            raise
    return results, periodic, failures


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """End the workers, so the pool fails its queued tasks instead of running them. A cell cut short
    has no ``result.json`` (written last, atomically): a rerun trains it again."""
    for process in list((pool._processes or {}).values()):  # the executor has no public kill
        process.terminate()


def _thresholds(results: list[dict], sweep, out: Path) -> dict[float, dict]:
    from shared.arm.params import ArmParams
    from shared.references import circle
    from shared.rl.sweep import controller_for, evaluate_policy, write_json
    from shared.trigger.policies import ThresholdPolicy
    from shared.trigger.tuning import tune_threshold

    data_seed = sweep.train.get("data_seed", 0)
    found = {}
    for rho in sweep.rhos:
        rates = [r["fast"]["mean"]["trigger_rate"] for r in results if r["algo"] == "ppo" and r["rho"] == rho]
        if not rates:
            continue
        target = math.fsum(rates) / len(rates)  # whatever order the cells finished in
        path = out / "baselines" / f"threshold_rho{rho:g}.json"
        if (done := _cached(path, target_rate=target, seeds=sweep.eval_seeds, data_seed=data_seed)) is not None:
            found[rho] = done
            continue
        tuned = tune_threshold(controller_for("fast", data_seed), target, circle(ArmParams()), sweep.eval_seeds)
        found[rho] = tuned | evaluate_policy(ThresholdPolicy(tuned["threshold_mm"]), rho, sweep.eval_seeds,
                                             "fast", data_seed) | {"data_seed": data_seed,
                                                                   "provenance": provenance(seeds=sweep.eval_seeds)}
        write_json(path, found[rho])
    return found


def cmd_sweep(args: argparse.Namespace) -> int:
    """Train and evaluate the grid in parallel; write table1.md/.csv/.json (Table I of the paper)."""
    from shared.rl import table
    from shared.rl.sweep import check_cells, periodic_baseline

    sweep = sweep_config(args)
    if args.jobs < 1:
        raise InputError("jobs", f"must be >= 1, got {args.jobs}")
    clarabel_seeds = [] if args.clarabel_seeds == "none" else parse_seeds(args.clarabel_seeds, "clarabel_seeds")
    out = output_dir(args.out, "out")
    done = check_cells(sweep, out)
    grid = len(sweep.algos) * len(sweep.rhos) * len(sweep.seeds)
    log.info("%d of %d cells already done as asked", done, grid)
    jobs = min(args.jobs, grid + len(clarabel_seeds))  # one process per task at most
    if jobs > (cpus := os.cpu_count() or 1):
        log.warning("--jobs %d on %d CPU(s): every job is a process training on a CPU of its own, about 0.4 GB "
                    "each; more jobs than CPUs only share them", jobs, cpus)
    results, periodic_clarabel, failures = _run_pool(sweep, out, clarabel_seeds, jobs)  # SIGTERM stops them too
    if failures:
        raise EtdeepcError(f"{len(failures)} task(s) failed: {', '.join(failures)}; the finished cells are kept "
                           f"and no table was written (rerun to retry them)")
    data_seed = sweep.train.get("data_seed", 0)
    periodic_fast = periodic_baseline(sweep.eval_seeds, "fast", data_seed)
    periodic_clarabel.sort(key=lambda p: p["seeds"])  # in seed order, not the order the tasks finished in
    clarabel = {"runs": [r for p in periodic_clarabel for r in p["runs"]]} if periodic_clarabel else None
    rows = table.learned_rows(results) + table.baseline_rows(periodic_fast, clarabel, _thresholds(results, sweep, out))
    found = table.checks(rows)
    header = _header(sweep)
    made_by = provenance(seeds=sweep.seeds)  # before the tables are rewritten, which would make the tree dirty
    record = {"rows": rows, "checks": found, "sweep": sweep.model_dump(mode="json"),
              "clarabel_seeds": clarabel_seeds, "provenance": made_by}
    _warn_if_another_grid(out / "table1.json", record["sweep"])
    write_together({out / "table1.md": table.markdown(rows, found, header), out / "table1.csv": table.csv_text(rows),
                     out / "table1.json": json.dumps(record, indent=2) + "\n"})
    print((out / "table1.md").read_text())
    return 0


def _header(sweep) -> str:
    """The table's title and how its rows were measured (only what this sweep ran)."""
    greedy = [name.upper() for name in ("ppo", "dqn") if name in sweep.algos]
    acting = ([f"{' and '.join(greedy)} act{'s' if len(greedy) == 1 else ''} greedily"] if greedy else []) + \
        (["A2C samples softmax(logits / 0.5) as the reference's A2C test"] if "a2c" in sweep.algos else [])
    clarabel = (f", and Clarabel (noise seed {sweep.eval_seeds[0]} for RL rows)" if sweep.clarabel_algos else "")
    return (f"# Table I: {', '.join(sweep.algos)} x rho {sweep.rhos} x seeds {sweep.seeds}, {sweep.steps} steps\n\n"
            f"Test: the paper's circle; {', '.join(acting)}; noise seeds {sweep.eval_seeds}; RMSE over the last 144 "
            "steps; mean ± std over training seeds (periodic and threshold: over noise seeds). Return = sum of "
            f"-(3.33 ||e||² + ρ δ) over 200 steps. Time = summed solve time per episode, fast backend{clarabel}. "
            "Checkpoints selected on validation circles, never on the test circle.")


def _warn_if_another_grid(path: Path, sweep: dict) -> None:
    """Say so when the table about to be replaced described another sweep (its cells stay on disk)."""
    try:
        before = json.loads(path.read_text()).get("sweep")
    except (OSError, ValueError, AttributeError):
        return
    if before is not None and before != sweep:
        keys = sorted(key for key in set(before) | set(sweep) if before.get(key) != sweep.get(key))
        differ = ", ".join(f"{key} {before.get(key)!r} -> {sweep.get(key)!r}" for key in keys)
        log.warning("%s describes another sweep (%s): this sweep replaces it when it finishes; its cells stay in "
                    "runs/", path, differ)


def register(sub: argparse._SubParsersAction) -> None:
    """Add `sweep`."""
    p = sub.add_parser("sweep", help="train + evaluate algos x rhos x seeds in parallel; write Table I",
                       description=cmd_sweep.__doc__)
    p.add_argument("--algos", default="dqn,a2c,ppo", help="comma-separated algorithms (default dqn,a2c,ppo)")
    p.add_argument("--rhos", default="0.1,0.5,1.0", help="comma-separated trigger prices (default 0.1,0.5,1.0)")
    p.add_argument("--seeds", default="0-4", help="training seeds, e.g. 0-4 (default 0-4)")
    p.add_argument("--eval-seeds", default="0-4", help="noise seeds of the test episodes (default 0-4)")
    p.add_argument("--clarabel-seeds", default="0-4",
                   help="noise seeds of periodic DeePC timed with Clarabel (~1.5 min each), or none (default 0-4)")
    p.add_argument("--jobs", type=int, default=2, help="parallel worker processes (default 2)")
    p.add_argument("--out", type=Path, default=Path("results"), help="output directory (default results)")
    add_train_options(p)
    p.set_defaults(func=cmd_sweep)
