"""`etdeepc collect`: record the ramp-and-hold data set and report its persistency of excitation."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from services.cli.options import emit_json, output_file, positive_int, seed_arg
from shared.arm.params import ArmParams
from shared.dataset import collect
from shared.deepc.config import DeePCConfig
from shared.deepc.hankel import excitation_report
from shared.deepc.model import build_model
from shared.errors import InputError
from shared.provenance import provenance
from shared.references import RAMP_HOLD_DURATION_S, RAMP_HOLD_RATE_HZ


def cmd_collect(args: argparse.Namespace) -> int:
    """Collect 1200 samples at 4 Hz through IK and the twin, save them, print the excitation report."""
    out = output_file(args.out or Path(f"runs/dataset_seed{args.seed}.npz"), "out", (".npz",))
    if out.exists():  # it may be the data set of a solver, a sweep or a results file
        raise InputError("out", f"{out} exists; collect does not overwrite a data set (delete it, or choose --out)")
    config = DeePCConfig()
    order = config.depth + args.state_dim
    samples = int(RAMP_HOLD_DURATION_S * RAMP_HOLD_RATE_HZ)
    if order > samples:
        raise InputError("state_dim", f"L + n = {order} exceeds the {samples} samples of the data set")
    dataset = collect(ArmParams(), seed=args.seed)
    dataset.meta["provenance"] = provenance(seed=args.seed)
    path = dataset.save(out)
    pe = excitation_report(dataset.u_steps, order)
    model = build_model(dataset.u_steps, dataset.y_mm, config)
    sv = model.singular_values
    print(f"data set: {path} ({len(dataset.u_steps)} samples, steps {dataset.u_steps.min():.0f}..."
          f"{dataset.u_steps.max():.0f}, FK branches {dataset.meta['fk_branches']})")
    print(f"persistency of excitation of order L + n = {config.depth} + {args.state_dim} = {order}: "
          f"rank {pe.rank} of {pe.full_rank} -> {'yes' if pe.persistently_exciting else 'NO'}; "
          f"input-Hankel singular values {pe.singular_values[0]:.4g} ... {pe.singular_values[-1]:.4g}")
    print(f"stacked Hankel [H_L(u); H_L(y)], L = {config.depth}: {(model.m + model.p) * config.depth} x "
          f"{len(dataset.u_steps) - config.depth + 1}, numerical rank {model.rank}; "
          f"singular values {sv[0]:.4g} ... {sv[model.rank - 1]:.4g}")
    deciles = np.quantile(sv[: model.rank], [1.0, 0.9, 0.5, 0.1, 0.0])
    print("singular value quantiles (max, 90%, median, 10%, min): " + ", ".join(f"{v:.4g}" for v in deciles))
    if args.json:
        emit_json({"path": str(path), "samples": len(dataset.u_steps), "pe_order": order, "pe_rank": pe.rank,
                   "pe_full_rank": pe.full_rank, "persistently_exciting": pe.persistently_exciting,
                   "hankel_rank": model.rank, "singular_values": sv.tolist(), "meta": dataset.meta})
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the subcommand."""
    p = sub.add_parser("collect", help="record the ramp-and-hold data set", description=cmd_collect.__doc__)
    p.add_argument("--seed", type=seed_arg, default=0, help="measurement-noise seed (default 0)")
    p.add_argument("--out", type=Path, default=None, help="new output .npz file (default runs/dataset_seed<S>.npz)")
    p.add_argument("--state-dim", type=positive_int, default=20,
                   help="state dimension n assumed in the excitation order L + n (default T_ini = 20)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on the last line")
    p.set_defaults(func=cmd_collect)
