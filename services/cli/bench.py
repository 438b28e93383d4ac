"""`etdeepc bench solver|arm`: benchmarks of the real code paths, printed as JSON."""

from __future__ import annotations

import argparse

from services.cli.options import add_controller_options, controller_from_args, emit_json
from services.cli.provenance import provenance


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


def _report(record: dict, args: argparse.Namespace) -> None:
    if args.json:
        emit_json(record | {"provenance": provenance()})
        return
    for key, value in record.items():
        print(f"{key:40s} {value}")


def register(sub: argparse._SubParsersAction) -> None:
    """Add `bench` and its targets."""
    bench = sub.add_parser("bench", help="benchmarks (solver, arm)", description=__doc__)
    targets = bench.add_subparsers(dest="target", required=True, metavar="TARGET")
    p = targets.add_parser("solver", help="QP backends: speed and exactness", description=cmd_bench_solver.__doc__)
    p.add_argument("--clarabel-instances", type=int, default=60,
                   help="instances per kind solved by clarabel (it takes ~0.3 s each; default 60)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    add_controller_options(p, backend=False)
    p.set_defaults(func=cmd_bench_solver)
    p = targets.add_parser("arm", help="forward kinematics: speed and accuracy", description=cmd_bench_arm.__doc__)
    p.add_argument("--poses", type=int, default=4000, help="random workspace poses (x3 variants; default 4000)")
    p.add_argument("--random-triples", type=int, default=4000, help="uniform random step triples (default 4000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random inputs (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    add_controller_options(p, backend=False)
    p.set_defaults(func=cmd_bench_arm)
