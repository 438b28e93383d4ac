"""The Table I sweep: a tiny grid end to end (parallel, resumable) and the acceptance checks."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services.cli.main import main
from shared.errors import InputError
from shared.rl import table
from shared.rl.sweep import Cell, SweepConfig, evaluated_as, finished

ROOT = Path(__file__).resolve().parents[2]


def _tiny(out, eval_seeds: str = "0") -> list[str]:
    return ["-q", "sweep", "--algos", "ppo", "--rhos", "0.5,1.0", "--seeds", "0", "--steps", "400",
            "--eval-seeds", eval_seeds, "--clarabel-seeds", "none", "--jobs", "2", "--out", str(out)]


def test_tiny_sweep_writes_table_and_resumes(tmp_path, capsys, caplog, monkeypatch) -> None:
    argv = _tiny(tmp_path)
    assert main(argv) == 0
    record = json.loads((tmp_path / "table1.json").read_text())
    methods = [(r["method"], r["rho"]) for r in record["rows"]]
    assert methods[:2] == [("PPO", 0.5), ("PPO", 1.0)] and ("DeePC (periodic)", None) in methods
    assert sum(m.startswith("Threshold") for m, _ in methods) == 2
    assert record["provenance"]["git_revision"]
    assert "PPO rho=1.0 <= 40 % triggers, RMSE <= 0.35 mm" in record["checks"]
    rows = list(csv.DictReader((tmp_path / "table1.csv").read_text().splitlines()))
    assert rows[0]["paper_trigger_pct_mean"] == "44.4" and float(rows[0]["trigger_pct_mean"]) > 0
    assert "| PPO | 0.5 |" in (tmp_path / "table1.md").read_text()
    stamp = (tmp_path / "runs" / "ppo_rho0.5_seed0" / "result.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(argv) == 0  # resumed: the finished cells are not trained again
    assert (tmp_path / "runs" / "ppo_rho0.5_seed0" / "result.json").stat().st_mtime_ns == stamp
    cell = tmp_path / "runs" / "ppo_rho1_seed0"
    trained = (cell / "policy.zip").stat().st_mtime_ns
    with caplog.at_level("WARNING", logger="services.cli.sweep"):
        assert main(_tiny(tmp_path, "0,1")) == 0  # other test seeds: evaluated, not retrained
    assert "describes another sweep (eval_seeds [0] -> [0, 1]): this sweep replaces it when" in caplog.text
    assert not list(tmp_path.glob("*.part"))
    result = json.loads((cell / "result.json").read_text())
    assert result["fast"]["seeds"] == [0, 1] and len(result["fast"]["runs"]) == 2
    assert (cell / "policy.zip").stat().st_mtime_ns == trained
    assert json.loads((tmp_path / "table1.json").read_text())["sweep"]["eval_seeds"] == [0, 1]
    table_before = (tmp_path / "table1.md").read_bytes()
    (cell / "policy.zip").write_bytes(b"not a zip")  # its evaluation fails in the worker process
    capsys.readouterr()
    assert main(argv) == 2
    assert "ppo_rho1_seed0" in capsys.readouterr().err and (tmp_path / "table1.md").read_bytes() == table_before
    (cell / "policy.zip").unlink()
    (cell / "result.json").unlink()
    assert main(argv) == 0  # retrained
    figures = tmp_path / "figures"
    assert main(["-q", "figures", "--runs", str(tmp_path / "runs"), "--out", str(figures), "--eval-seeds", "0"]) == 0
    for name in ("fig3_rho_effect", "fig4_multistep", "training_curves", "path3d", "learned_vs_threshold"):
        assert (figures / f"{name}.png").stat().st_size > 10_000, name
    record = json.loads((figures / "figures.json").read_text())
    assert len(record["equal_rate"]) == 2 and all(0 < v["rmse_mm"][0] < 1 for v in record["equal_rate"].values())
    assert sorted(record["figures"]) == sorted(str(p) for p in figures.glob("*.png"))
    assert sorted(p.name for p in figures.iterdir()) == sorted([*(Path(f).name for f in record["figures"]),
                                                               "figures.json"])  # nothing drawn aside is left

    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt

    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in figures.iterdir()}
    monkeypatch.setattr("services.cli.rl_plots.path_3d", interrupted)  # the last figure of the set
    assert main(["-q", "figures", "--runs", str(tmp_path / "runs"), "--out", str(figures), "--eval-seeds", "0"]) == 130
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in figures.iterdir()} == before  # the earlier set
    monkeypatch.undo()
    for curve in (tmp_path / "runs").glob("*/curve.csv"):
        curve.unlink()
    with caplog.at_level("WARNING", logger="services.cli.figures"):  # into the earlier set's directory
        assert main(["-q", "figures", "--runs", str(tmp_path / "runs"), "--out", str(figures),
                     "--eval-seeds", "0"]) == 0
    assert "training_curves.png is not drawn" in caplog.text and "no curve.csv in" in caplog.text
    assert (figures / "fig3_rho_effect.png").stat().st_mtime_ns > before["fig3_rho_effect.png"][1]
    assert not (figures / "training_curves.png").exists()  # the earlier set's would pass for this one's
    assert sorted(p.name for p in figures.glob("*.png")) == sorted(
        Path(f).name for f in json.loads((figures / "figures.json").read_text())["figures"])


def test_a_cell_done_with_another_configuration_is_refused(tmp_path) -> None:
    cell = Cell("ppo", 0.5, 0)
    directory = tmp_path / "runs" / cell.name
    directory.mkdir(parents=True)
    other = cell.train_config(SweepConfig(steps=1000))
    (directory / "result.json").write_text(json.dumps({"train_config": other.model_dump(mode="json")}))
    assert finished(directory, other) is not None
    with pytest.raises(InputError, match=r"another configuration \(steps 1000 there, 2000 now\)"):
        finished(directory, cell.train_config(SweepConfig(steps=2000)))


@pytest.mark.parametrize("text", ['{"train_config": {"algo": "pp', '{"train_config": 5}', "[]", "\udcff"])
def test_a_damaged_cell_result_is_named(tmp_path, text) -> None:
    directory = tmp_path / "runs" / "ppo_rho0.5_seed0"
    directory.mkdir(parents=True)
    (directory / "result.json").write_text(text, errors="surrogateescape")
    with pytest.raises(InputError, match="is not a cell result of etdeepc sweep") as info:
        finished(directory, Cell("ppo", 0.5, 0).train_config(SweepConfig()))
    assert info.value.field == str(directory / "result.json")


def test_a_cell_result_without_its_evaluation_is_evaluated_again_and_a_damaged_baseline_recomputed(tmp_path):
    from services.cli.sweep import _cached

    assert evaluated_as({"train_config": {}, "fast": "?"}) == {"fast": [], "clarabel": []}
    baseline = tmp_path / "threshold_rho1.json"
    baseline.write_text("{broken")
    assert _cached(baseline, rho=1.0) is None
    baseline.write_text(json.dumps({"rho": 1.0, "threshold_mm": 0.3}))
    assert _cached(baseline, rho=1.0) == {"rho": 1.0, "threshold_mm": 0.3}


def test_a_killed_sweep_takes_its_workers_with_it(tmp_path) -> None:
    sweep = subprocess.Popen([sys.executable, "-m", "services.cli.main", "sweep", "--algos", "ppo", "--rhos", "1",
                              "--seeds", "0-3", "--steps", "20000", "--clarabel-seeds", "none", "--eval-seeds", "0",
                              "--jobs", "2", "--out", str(tmp_path)], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    children = Path(f"/proc/{sweep.pid}/task/{sweep.pid}/children")
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "runs" / "ppo_rho1_seed1").is_dir():  # both workers are training
            assert time.monotonic() < deadline and sweep.poll() is None, "the sweep's workers did not start"
            time.sleep(0.2)
        workers = [int(pid) for pid in children.read_text().split()]
    except BaseException:
        sweep.terminate()  # it stops its workers: nothing goes on training after a failed start
        print(sweep.communicate(timeout=60)[1][-2000:])
        raise
    sweep.kill()
    sweep.wait(10)

    def running(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"  # not a zombie
        except (FileNotFoundError, IndexError):
            return False

    deadline = time.monotonic() + 30
    while alive := [pid for pid in workers if running(pid)]:
        assert time.monotonic() < deadline, f"worker(s) {alive} still run after the sweep was killed"
        time.sleep(0.2)
    assert len(workers) >= 2


def test_a_stale_cell_or_a_bad_setting_stops_the_sweep_before_any_work(tmp_path, capsys) -> None:
    argv = _tiny(tmp_path)
    stale = tmp_path / "runs" / "ppo_rho0.5_seed0"
    stale.mkdir(parents=True)
    other = Cell("ppo", 0.5, 0).train_config(SweepConfig(steps=1000))
    (stale / "result.json").write_text(json.dumps({"train_config": other.model_dump(mode="json")}))
    assert main(argv) == 2
    assert "another configuration" in capsys.readouterr().err
    assert not (tmp_path / "runs" / "ppo_rho1_seed0").exists() and not (tmp_path / "table1.md").exists()
    assert main([*argv, "--reference", "square"]) == 2
    assert "reference.kind" in capsys.readouterr().err


def _row(method: str, rho, trigger: float, rmse: float) -> dict:
    return {"method": method, "rho": rho, "trigger_pct": [trigger, 0.0], "rmse_mm": [rmse, 0.0]}


def test_checks_follow_the_acceptance_criteria() -> None:
    rows = [_row("PPO", 0.1, 100.0, 0.144), _row("PPO", 0.5, 45.0, 0.23), _row("PPO", 1.0, 36.0, 0.28),
            _row("DQN", 0.1, 80.0, 0.16), _row("DQN", 0.5, 85.0, 0.20),
            _row("Threshold 0.3 mm", 1.0, 36.0, 0.29), _row("Threshold 0.2 mm", 0.5, 45.0, 0.22)]
    found = table.checks(rows)
    assert found["PPO monotone in rho"]["passed"]
    assert not found["DQN monotone in rho"]["passed"]  # trigger rate rose with rho
    assert found["PPO rho=1.0 <= 40 % triggers, RMSE <= 0.35 mm"]["passed"]
    assert found["PPO rho=1 RMSE <= threshold at equal rate"]["passed"]
    assert not found["PPO rho=0.5 RMSE <= threshold at equal rate"]["passed"]


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_an_interrupted_sweep_trains_no_further_cell(tmp_path, monkeypatch, how) -> None:
    """Ctrl-C or SIGTERM after the first cell: the workers stop, the queued cells are not trained on the way out."""
    from services.cli import sweep as sweep_cli

    every = sweep_cli.as_completed
    default = signal.getsignal(signal.SIGTERM)

    def interrupted(futures):
        for future in every(futures):
            yield future
            if how == "ctrl-c":
                raise KeyboardInterrupt
            assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL  # else the signal would end pytest
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(sweep_cli, "as_completed", interrupted)
    argv = ["-q", "sweep", "--algos", "ppo", "--rhos", "1.0", "--seeds", "0-5", "--steps", "200", "--eval-seeds", "0",
            "--clarabel-seeds", "none", "--jobs", "1", "--out", str(tmp_path)]
    assert main(argv) == (130 if how == "ctrl-c" else 143)
    assert len(list((tmp_path / "runs").glob("*/result.json"))) <= 2 and not (tmp_path / "table1.md").exists()
    assert signal.getsignal(signal.SIGTERM) == default


def test_a_sweep_stopped_during_a_cell_keeps_what_the_cell_reached(tmp_path) -> None:
    """SIGTERM to a running sweep: its worker's training stops as `etdeepc train` does, keeping its
    weights (interrupted.*), and the worker leaves nothing for the resource tracker to clean up."""
    cell = tmp_path / "runs" / "ppo_rho1_seed0"
    argv = [sys.executable, "-m", "services.cli.main", "sweep", "--algos", "ppo", "--rhos", "1", "--seeds", "0",
            "--steps", "50000", "--eval-seeds", "0", "--clarabel-seeds", "none", "--jobs", "1", "--out", str(tmp_path)]
    sweep = subprocess.Popen(argv, cwd=Path(__file__).parents[2], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (cell / "curve.csv").is_file() and time.monotonic() < deadline:  # training has begun
            time.sleep(0.2)
        time.sleep(1.0)
        sweep.send_signal(signal.SIGTERM)
        _, err = sweep.communicate(timeout=60)
    finally:
        sweep.kill()
    assert sweep.returncode == 143, err[-2000:]
    assert json.loads((cell / "interrupted.json").read_text())["stopped_by"] == "Terminated"
    assert (cell / "interrupted.zip").is_file() and not (cell / "result.json").exists()
    assert "leaked semaphore" not in err


def test_table_rows_do_not_depend_on_the_order_cells_finished_in() -> None:
    def cell(seed: int, rate: float) -> dict:
        mean = {"return": -200.0 - rate, "trigger_rate": rate, "rmse_mm": rate / 3, "decision_time_s": 0.01}
        return {"algo": "ppo", "rho": 1.0, "seed": seed, "fast": {"mean": mean}}

    results = [cell(0, 0.1), cell(1, 0.2), cell(2, 0.3)]  # (0.1 + 0.2) + 0.3 != (0.3 + 0.2) + 0.1
    assert table.learned_rows(results) == table.learned_rows(results[::-1])


def test_table_rows_are_mean_and_spread_of_the_cells_means() -> None:
    """Each cell first averages its test episodes; the row is the mean +- population std of those cell means."""
    def cell(seed: int, rates: list[float], rmse: float) -> dict:
        runs = [{"return": -100.0 * r, "trigger_rate": r, "rmse_mm": rmse, "decision_time_s": r / 10} for r in rates]
        mean = {k: float(np.mean([run[k] for run in runs])) for k in runs[0]}
        return {"algo": "a2c", "rho": 0.5, "seed": seed, "fast": {"mean": mean, "runs": runs, "seeds": [0, 1]},
                "clarabel": {"mean": {"decision_time_s": 2.0 + seed}}}

    (row,) = table.learned_rows([cell(1, [0.5, 0.5], 0.3), cell(0, [0.2, 0.4], 0.1)])
    assert (row["method"], row["rho"], row["n"], row["note"]) == ("A2C", 0.5, 2, "seeds [0, 1]")
    assert row["trigger_pct"] == pytest.approx([40.0, 10.0])  # cell means 30 % and 50 %, not the four episodes
    assert row["return"] == pytest.approx([-40.0, 10.0]) and row["rmse_mm"] == pytest.approx([0.2, 0.1])
    assert row["time_fast_s"] == pytest.approx([0.04, 0.01]) and row["time_clarabel_s"] == pytest.approx([2.5, 0.5])
    assert table.mean_std([1.0, 3.0]) == (2.0, 1.0)
    assert row["paper_trigger_pct"] == [88.1, 2.0]


def test_a_cell_is_evaluated_at_its_own_rho() -> None:
    """Table I's return pays rho per solve at the cell's rho; only the price differs between two rhos."""
    from shared.rl.sweep import evaluate_policy
    from shared.trigger.policies import ThresholdPolicy

    cheap, dear = (evaluate_policy(ThresholdPolicy(0.3), rho, [0]) for rho in (0.5, 2.0))
    assert cheap["mean"]["solves"] == dear["mean"]["solves"] > 0
    assert dear["mean"]["return"] - cheap["mean"]["return"] == pytest.approx(-1.5 * cheap["mean"]["solves"])
    assert set(cheap["mean"]) == {"return", "trigger_rate", "rmse_mm", "rmse_full_mm", "decision_time_s", "solves"}


@pytest.mark.parametrize("trigger, rmse, passed", [(36.0, 0.28, True), (40.0, 0.35, True), (45.0, 0.28, False),
                                                   (36.0, 0.36, False)])
def test_ppo_at_rho_one_must_trigger_at_most_40_percent_within_035_mm(trigger, rmse, passed) -> None:
    found = table.checks([_row("PPO", 0.5, 50.0, 0.2), _row("PPO", 1.0, trigger, rmse)])
    check = found["PPO rho=1.0 <= 40 % triggers, RMSE <= 0.35 mm"]
    assert check["passed"] is passed and (check["trigger_pct"], check["rmse_mm"]) == (trigger, rmse)


def _curve(directory: Path, episodes: int, data_seed: int = 0) -> Path:
    directory.mkdir(parents=True)
    rows = [f"{k},{200 * k},-300,-300,0.5" for k in range(1, episodes + 1)]
    (directory / "curve.csv").write_text("\n".join(["episode,timesteps,return,raw_return,trigger_rate", *rows]) + "\n")
    (directory / "config.json").write_text(json.dumps({"config": {"data_seed": data_seed}}))
    return directory


def test_figures_read_every_curve_first_and_keep_runs_of_one_length(tmp_path, caplog) -> None:
    from services.cli.figures import _check_data_seed, _training_curves

    runs = {("ppo", 1.0, seed): _curve(tmp_path / f"ppo_rho1_seed{seed}", 250 if seed < 2 else 2) for seed in range(3)}
    with caplog.at_level("WARNING", logger="services.cli.figures"):
        curves = _training_curves(runs)
    assert [len(c["timesteps"]) for c in curves["ppo"][1.0]] == [250, 250]  # not cut to the short run's 2
    assert "ppo_rho1_seed2/curve.csv end(s) before the other runs' 250 episodes" in caplog.text
    (runs["ppo", 1.0, 1] / "curve.csv").write_text("episode,timesteps,return,raw_return,trigger_rate\n1,200,-")
    with pytest.raises(InputError, match="a row without a number") as info:
        _training_curves(runs)
    assert info.value.field == str(runs["ppo", 1.0, 1] / "curve.csv")
    (runs["ppo", 1.0, 1] / "curve.csv").write_text("")
    with pytest.raises(InputError, match="without episodes"):
        _training_curves(runs)
    _check_data_seed(runs, 0)
    with pytest.raises(InputError, match="trained on the data set of seed 0, .* pass --data-seed 0") as info:
        _check_data_seed(runs, 3)
    assert info.value.field == "data_seed"


def test_a_cell_another_sweep_works_on_is_refused_and_left_alone(tmp_path) -> None:
    import fcntl
    import os

    from shared.errors import EtdeepcError
    from shared.rl.sweep import run_cell

    directory = tmp_path / "runs" / "ppo_rho1_seed0"
    directory.mkdir(parents=True)
    holder = os.open(directory, os.O_RDONLY)  # as a running sweep's worker holds it
    try:
        fcntl.flock(holder, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(EtdeepcError, match="another sweep is working on this cell"):
            run_cell(Cell("ppo", 1.0, 0), SweepConfig(steps=200), tmp_path)
        assert list(directory.iterdir()) == []
    finally:
        os.close(holder)


def test_the_tables_header_describes_only_what_the_sweep_ran():
    from services.cli.sweep import _header
    from shared.rl.sweep import SweepConfig

    results = Path(__file__).parents[2] / "results"
    full = SweepConfig.model_validate(json.loads((results / "table1.json").read_text())["sweep"])
    assert _header(full) in (results / "table1.md").read_text()  # the committed table's, word for word
    ppo_only = _header(full.model_copy(update={"algos": ["ppo"], "clarabel_algos": []}))
    assert "PPO acts greedily;" in ppo_only and "A2C" not in ppo_only and "DQN" not in ppo_only
    assert "Clarabel" not in ppo_only and "fast backend. Checkpoints" in ppo_only
