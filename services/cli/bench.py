"""`etdeepc bench solver|arm|episode|train|loop|recorder`: benchmarks of the real code paths, printed as JSON."""

from __future__ import annotations

import argparse
import functools
from collections.abc import Callable
from typing import get_args

from services.cli.host_steal import cpu_times, steal_fraction
from services.cli.options import add_controller_options, controller_from_args, emit_json, positive_int, seed_arg
from services.cpu_latency import CPU_LATENCY_HELP, cpu_latency_request
from shared.messages import Backend
from shared.provenance import provenance


def cmd_bench_solver(args: argparse.Namespace) -> int:
    """Time the fast and clarabel backends on closed-loop and active-bound instances; check exactness."""
    from services.cli.bench_solver import bench_solver

    record = bench_solver(controller_from_args(args, backend="fast"), clarabel_max=args.clarabel_instances)
    _report(record, args)
    return 0


def cmd_bench_arm(args: argparse.Namespace) -> int:
    """Time the forward kinematics and check it against the general solve."""
    from services.cli.bench_arm import bench_arm

    record = bench_arm(controller_from_args(args, backend="fast"), poses=args.poses,
                       random_triples=args.random_triples, seed=args.seed)
    _report(record, args)
    return 0


def cmd_bench_episode(args: argparse.Namespace) -> int:
    """Wall time of whole closed-loop episodes (twin + loop + solver), periodic DeePC on the circle."""
    import time

    import numpy as np

    from shared.arm.params import ArmParams
    from shared.episode import twin_episode
    from shared.references import circle
    from shared.trigger.policies import PeriodicPolicy

    controller = controller_from_args(args)
    reference = circle(ArmParams(), args.steps)
    walls, solve_times = [], []
    for seed in range(args.repeats):
        start = time.perf_counter()
        metrics = twin_episode(controller, PeriodicPolicy(), reference, seed, 0.5).metrics()
        walls.append(time.perf_counter() - start)
        solve_times.append(metrics["decision_time_s"])
    record = {"wall_s_median": float(np.median(walls)), "wall_s_max": float(np.max(walls)),
              "decision_time_s_median": float(np.median(solve_times)), "steps": args.steps,
              "repeats": args.repeats, "backend": controller.solver.name}
    _report(record, args)
    return 0


def cmd_bench_train(args: argparse.Namespace) -> int:
    """Steps per second of one RL training run (default: PPO, 50k steps) and where the time goes."""
    from services.cli.bench_train import bench_train
    from services.cli.train import check_rho
    from shared.rl.config import check_algo

    record = bench_train(check_algo(args.algo), steps=args.steps, rho=check_rho(args.rho), seed=args.seed,
                         ablation_steps=args.ablation)
    _report(record, args)
    return 0


def cmd_bench_loop(args: argparse.Namespace) -> int:
    """Pose -> decision -> (solve) -> command round trip through the real agent and solver processes, and
    each run's transport floor: the same messages over the same router between relays that do no work."""
    from services.cli.bench_loop import bench_loop

    with cpu_latency_request(args.cpu_latency_us):
        record = bench_loop(args.steps, args.policy, args.backend, mode=args.mode, repeats=args.repeats,
                            router_io_threads=args.router_io_threads)
    _report(record | {"cpu_latency_us": args.cpu_latency_us}, args)
    return 0


def cmd_bench_recorder(args: argparse.Namespace) -> int:
    """Sustained write rate of the recorder process and messages lost."""
    from services.cli.bench_recorder import bench_recorder

    _report(bench_recorder(args.messages), args)
    return 0


def _report(record: dict, args: argparse.Namespace) -> None:
    record = record | {"host_steal_fraction": steal_fraction(getattr(args, "host_times_at_start", None))}
    if args.json:
        emit_json(record | {"provenance": provenance()})
        return
    for key, value in record.items():
        print(f"{key:40s} {value}")


def _on_host(cmd: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """``cmd`` with the host's CPU times read when it starts, for the steal fraction of its record."""
    @functools.wraps(cmd)
    def run(args: argparse.Namespace) -> int:
        args.host_times_at_start = cpu_times()
        return cmd(args)

    return run


def register(sub: argparse._SubParsersAction) -> None:
    """Add `bench` and its targets."""
    bench = sub.add_parser("bench", help="benchmarks of the real code paths", description=__doc__)
    targets = bench.add_subparsers(dest="target", required=True, metavar="TARGET")
    p = targets.add_parser("solver", help="QP backends: speed and exactness", description=cmd_bench_solver.__doc__)
    p.add_argument("--clarabel-instances", type=positive_int, default=60,
                   help="instances per kind solved by clarabel (it takes ~0.4 s each; default 60)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    add_controller_options(p, backend=False)
    p.set_defaults(func=_on_host(cmd_bench_solver))
    p = targets.add_parser("arm", help="forward kinematics: speed and accuracy", description=cmd_bench_arm.__doc__)
    p.add_argument("--poses", type=positive_int, default=4000,
                   help="random workspace poses (x3 variants; default 4000)")
    p.add_argument("--random-triples", type=positive_int, default=4000,
                   help="uniform random step triples (default 4000)")
    p.add_argument("--seed", type=seed_arg, default=0, help="seed of the random inputs (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    add_controller_options(p, backend=False)
    p.set_defaults(func=_on_host(cmd_bench_arm))
    p = targets.add_parser("episode", help="wall time of whole periodic episodes",
                           description=cmd_bench_episode.__doc__)
    p.add_argument("--steps", type=positive_int, default=200, help="episode length (default 200)")
    p.add_argument("--repeats", type=positive_int, default=5, help="episodes (seeds 0..n-1; default 5)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    add_controller_options(p)
    p.set_defaults(func=_on_host(cmd_bench_episode))
    p = targets.add_parser("train", help="RL training speed (steps/s, seconds for 50k) and its breakdown",
                           description=cmd_bench_train.__doc__)
    p.add_argument("--algo", default="ppo", help="dqn | a2c | ppo (default ppo)")
    p.add_argument("--steps", type=positive_int, default=50_000, help="steps of the timed run (default 50000)")
    p.add_argument("--rho", type=float, default=1.0, help="trigger price of the run (default 1.0)")
    p.add_argument("--seed", type=seed_arg, default=0, help="seed of the run (default 0)")
    p.add_argument("--ablation", type=seed_arg, default=0, metavar="STEPS",
                   help="also time STEPS-step runs with SB3's rollout forward and with 2 torch threads")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=_on_host(cmd_bench_train))
    p = targets.add_parser("loop", help="distributed loop round trip over the router",
                           description=cmd_bench_loop.__doc__)
    p.add_argument("--steps", type=int, default=1000,
                   help="episode length; the first 20 steps are warm-up and not timed (default 1000)")
    p.add_argument("--repeats", type=int, default=1,
                   help="episodes, each with fresh processes; percentiles over all of them (default 1)")
    p.add_argument("--policy", default="periodic", help="trigger policy of the agent (default periodic)")
    p.add_argument("--backend", choices=get_args(Backend), default="fast", help="solver backend (default fast)")
    p.add_argument("--mode", choices=("client", "peer"), default="client",
                   help="client: everything through the router (default); peer: direct links after discovery")
    p.add_argument("--router-io-threads", type=int, choices=(0, 1), default=0,
                   help="the embedded router's Zenoh workers: 0, Zenoh's pools, as the router service and `up` "
                        "(default); 1: one worker, about 0.1 ms faster, but a slow subscriber can lose messages")
    p.add_argument("--cpu-latency-us", type=int, default=None, metavar="US", help=CPU_LATENCY_HELP)
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=_on_host(cmd_bench_loop))
    p = targets.add_parser("recorder", help="recorder write rate and loss", description=cmd_bench_recorder.__doc__)
    p.add_argument("--messages", type=positive_int, default=100_000, help="messages to publish (default 100000)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=_on_host(cmd_bench_recorder))
