"""Table I of the paper from sweep results: rows, acceptance checks, and Markdown/CSV/JSON text."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence

import numpy as np

from shared.rl.config import ALGOS

# Paper Table I, mean +- std over 5 seeds: (return, trigger %, RMSE mm, time s) as (mean, std).
PAPER_TABLE1: dict[tuple[str, float | None], tuple[tuple[float, float] | None, ...]] = {
    ("dqn", 0.1): ((-118.19, 0.98), (82.8, 1.5), (0.157, 0.005), (7.33, 0.17)),
    ("dqn", 0.5): ((-171.60, 1.70), (45.1, 1.3), (0.242, 0.003), (4.01, 0.14)),
    ("dqn", 1.0): ((-213.00, 1.50), (39.2, 1.2), (0.266, 0.006), (3.49, 0.10)),
    ("a2c", 0.1): ((-118.43, 1.09), (99.0, 0.4), (0.144, 0.002), (8.75, 0.05)),
    ("a2c", 0.5): ((-190.09, 1.91), (88.1, 2.0), (0.161, 0.006), (7.79, 0.16)),
    ("a2c", 1.0): ((-244.84, 6.97), (59.6, 3.4), (0.238, 0.016), (5.29, 0.30)),
    ("ppo", 0.1): ((-129.65, 1.01), (100.0, 0.0), (0.144, 0.001), (8.89, 0.07)),
    ("ppo", 0.5): ((-162.97, 0.90), (44.4, 0.5), (0.230, 0.002), (3.95, 0.04)),
    ("ppo", 1.0): ((-207.23, 2.74), (33.9, 0.5), (0.288, 0.005), (3.02, 0.07)),
    ("periodic", None): (None, (100.0, 0.0), (0.144, 0.001), (8.94, 0.07)),
}
PPO_RHO1_MAX_TRIGGER = 0.40
PPO_RHO1_MAX_RMSE_MM = 0.35


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and population standard deviation (the paper's mean +- std over seeds)."""
    array = np.asarray(values, dtype=float)
    return float(array.mean()), float(array.std())


def _stat(values: Sequence[float], scale: float = 1.0) -> list[float]:
    return list(mean_std([scale * v for v in values]))


def _paper(key: tuple[str, float | None]) -> dict:
    found = PAPER_TABLE1.get(key)
    names = ("paper_return", "paper_trigger_pct", "paper_rmse_mm", "paper_time_s")
    if not found:
        return dict.fromkeys(names)
    return {name: None if pair is None else list(pair) for name, pair in zip(names, found, strict=True)}


def learned_rows(results: Sequence[dict]) -> list[dict]:
    """One row per (algorithm, rho): mean +- std over training seeds of each cell's mean over noise seeds.

    Cells are taken in seed order, whatever order they finished in (a float sum depends on it).
    """
    groups: dict[tuple[str, float], list[dict]] = {}
    for result in sorted(results, key=lambda r: r["seed"]):
        groups.setdefault((result["algo"], result["rho"]), []).append(result)
    rows = []
    for (algo, rho), cell_results in sorted(groups.items(), key=lambda kv: (ALGOS.index(kv[0][0]), kv[0][1])):
        fast = [r["fast"]["mean"] for r in cell_results]
        clarabel = [r["clarabel"]["mean"]["decision_time_s"] for r in cell_results if "clarabel" in r]
        rows.append({"method": algo.upper(), "rho": rho, "n": len(cell_results),
                     "return": _stat([m["return"] for m in fast]),
                     "trigger_pct": _stat([m["trigger_rate"] for m in fast], 100.0),
                     "rmse_mm": _stat([m["rmse_mm"] for m in fast]),
                     "time_fast_s": _stat([m["decision_time_s"] for m in fast]),
                     "time_clarabel_s": _stat(clarabel) if clarabel else None,
                     **_paper((algo, rho)), "note": f"seeds {sorted(r['seed'] for r in cell_results)}"})
    return rows


def baseline_rows(periodic_fast: dict, periodic_clarabel: dict | None, thresholds: dict[float, dict]) -> list[dict]:
    """Periodic DeePC and the threshold rule tuned to PPO's trigger rate at each rho (std over noise seeds)."""
    runs = periodic_fast["runs"]
    rows = [{"method": "DeePC (periodic)", "rho": None, "n": len(runs), "return": None,
             "trigger_pct": _stat([r["trigger_rate"] for r in runs], 100.0),
             "rmse_mm": _stat([r["rmse_mm"] for r in runs]),
             "time_fast_s": _stat([r["decision_time_s"] for r in runs]),
             "time_clarabel_s": _stat([r["decision_time_s"] for r in periodic_clarabel["runs"]])
             if periodic_clarabel else None, **_paper(("periodic", None)), "note": "noise seeds " +
             ",".join(map(str, periodic_fast["seeds"]))}]
    for rho, entry in sorted(thresholds.items()):
        runs = entry["runs"]
        rows.append({"method": f"Threshold {entry['threshold_mm']:.4f} mm", "rho": rho, "n": len(runs),
                     "return": _stat([r["return"] for r in runs]),
                     "trigger_pct": _stat([r["trigger_rate"] for r in runs], 100.0),
                     "rmse_mm": _stat([r["rmse_mm"] for r in runs]),
                     "time_fast_s": _stat([r["decision_time_s"] for r in runs]), "time_clarabel_s": None,
                     **_paper(("threshold", rho)),
                     "note": f"tuned to PPO's {100 * entry['target_rate']:.1f} % at rho={rho:g}"})
    return rows


def checks(rows: Sequence[dict]) -> dict[str, dict]:
    """The acceptance criteria of the RL trigger, evaluated on the table's means."""
    found: dict[str, dict] = {}
    for method in ("DQN", "A2C", "PPO"):
        mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r["rho"])
        if len(mine) < 2:
            continue
        rates = [r["trigger_pct"][0] for r in mine]
        errors = [r["rmse_mm"][0] for r in mine]
        falls = all(a >= b for a, b in zip(rates, rates[1:], strict=False))
        rises = all(a <= b for a, b in zip(errors, errors[1:], strict=False))
        found[f"{method} monotone in rho"] = {"passed": falls and rises,
            "rhos": [r["rho"] for r in mine], "trigger_pct": rates, "rmse_mm": errors}
    ppo1 = next((r for r in rows if r["method"] == "PPO" and r["rho"] == 1.0), None)
    if ppo1:
        passed = ppo1["trigger_pct"][0] <= 100 * PPO_RHO1_MAX_TRIGGER and ppo1["rmse_mm"][0] <= PPO_RHO1_MAX_RMSE_MM
        found["PPO rho=1.0 <= 40 % triggers, RMSE <= 0.35 mm"] = {"passed": passed,
            "trigger_pct": ppo1["trigger_pct"][0], "rmse_mm": ppo1["rmse_mm"][0]}
    for row in rows:
        if not row["method"].startswith("Threshold"):
            continue
        ppo = next((r for r in rows if r["method"] == "PPO" and r["rho"] == row["rho"]), None)
        if ppo:
            found[f"PPO rho={row['rho']:g} RMSE <= threshold at equal rate"] = {
                "passed": ppo["rmse_mm"][0] <= row["rmse_mm"][0], "ppo_rmse_mm": ppo["rmse_mm"][0],
                "threshold_rmse_mm": row["rmse_mm"][0], "ppo_trigger_pct": ppo["trigger_pct"][0],
                "threshold_trigger_pct": row["trigger_pct"][0]}
    return found


def _fmt(value, digits: int) -> str:
    if value is None:
        return "--"
    if isinstance(value, list):
        return f"{value[0]:.{digits}f} ± {value[1]:.{digits}f}"
    return f"{value:g}" if isinstance(value, float) else str(value)


def markdown(rows: Sequence[dict], found: dict[str, dict], header: str) -> str:
    """Table I as Markdown (ours beside the paper's) with the acceptance checks."""
    lines = [header, "",
             "| Method | ρ | n | Return | Trigger (%) | RMSE (mm) | Time fast (s) | Time Clarabel (s) "
             "| paper Return | paper Trigger (%) | paper RMSE (mm) | paper Time (s) | note |",
             "|" + "---|" * 13]
    for r in rows:
        cells = [r["method"], _fmt(r["rho"], 1), str(r["n"]), _fmt(r["return"], 2), _fmt(r["trigger_pct"], 1),
                 _fmt(r["rmse_mm"], 3), _fmt(r["time_fast_s"], 4), _fmt(r["time_clarabel_s"], 2),
                 _fmt(r["paper_return"], 2), _fmt(r["paper_trigger_pct"], 1), _fmt(r["paper_rmse_mm"], 3),
                 _fmt(r["paper_time_s"], 2), r["note"]]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Acceptance checks:", ""]
    lines += [f"- {'PASS' if v['passed'] else 'FAIL'}: {k}" for k, v in found.items()]
    return "\n".join(lines) + "\n"


def csv_text(rows: Sequence[dict]) -> str:
    """One CSV line per row; each statistic as <name>_mean and <name>_std."""
    stats = ("return", "trigger_pct", "rmse_mm", "time_fast_s", "time_clarabel_s", "paper_return",
             "paper_trigger_pct", "paper_rmse_mm", "paper_time_s")
    fields = ["method", "rho", "n"] + [f"{s}_{part}" for s in stats for part in ("mean", "std")] + ["note"]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        flat = {"method": r["method"], "rho": r["rho"], "n": r["n"], "note": r["note"]}
        for s in stats:
            pair = r[s] or (None, None)
            flat[f"{s}_mean"], flat[f"{s}_std"] = pair
        writer.writerow(flat)
    return buffer.getvalue()
