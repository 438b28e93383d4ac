"""The etdeepc command line: JSON contracts, files and clear errors."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.cli.main import main
from shared.references import circle


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory, dataset):
    return str(dataset.save(tmp_path_factory.mktemp("data") / "dataset.npz"))


def _json_tail(capsys) -> dict:
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def test_evaluate_json_contract(capsys, dataset_file, tmp_path):
    plot = tmp_path / "p.png"
    assert main(["evaluate", "--policy", "threshold:0.235", "--reference", "circle", "--seed", "1",
                 "--dataset", dataset_file, "--plot", str(plot), "--json"]) == 0
    record = _json_tail(capsys)
    for key in ("rmse_mm", "rmse_full_mm", "trigger_rate", "decision_time_s", "return", "steps"):
        assert key in record
    assert 0.0 < record["trigger_rate"] < 1.0 and record["steps"] == 200
    assert record["rmse_mm"] < record["rmse_full_mm"]
    assert plot.stat().st_size > 10_000
    assert record["provenance"]["versions"]["numpy"]


def test_evaluate_file_reference_and_its_errors(capsys, caplog, dataset_file, tmp_path, params):
    good = tmp_path / "ref.csv"
    rows = circle(params, 30)
    good.write_text("x_mm,y_mm,z_mm\n" + "\n".join(",".join(map(str, r)) for r in rows))
    assert main(["evaluate", "--reference", f"file:{good}", "--dataset", dataset_file, "--json"]) == 0
    assert _json_tail(capsys)["steps"] == 30
    with caplog.at_level("WARNING"):
        assert main(["evaluate", "--reference", f"file:{good}", "--steps", "10", "--dataset", dataset_file]) == 0
    assert any(r.getMessage() == f"--steps 10 ignored: the episode follows the 30 rows of {good}"
               for r in caplog.records)
    bad = tmp_path / "bad.csv"
    bad.write_text("x_mm,y_mm,z_mm\n0,0,-93\n0,0,-50\n")
    assert main(["evaluate", "--reference", f"file:{bad}", "--dataset", dataset_file]) == 2
    assert f"{bad} line 3: [0.0, 0.0, -50.0] mm is outside the workspace" in capsys.readouterr().err


@pytest.mark.parametrize("args,needle", [
    (["--policy", "threshold:abc"], "policy: threshold 'abc' is not a number"),
    (["--policy", "no/such/file.zip"], "policy: 'no/such/file.zip' is neither periodic, threshold:<mm> nor"),
    (["--policy", "p" * 5000], "(5000 characters) is no file name this system accepts (File name too long)"),
    (["--backend", "fast", "--rank", "600"], "rank: r = 600 exceeds the numerical rank 270"),
    (["--rank", "x"], "rank: 'x' is neither an integer nor 'full'"),
    (["--rank", "0"], "rank: must be an integer >= 1 or 'full', got 0"),
    (["--steps", "0"], "steps"),
    (["--rho", "nan"], "rho: must be a number in [0, 1e+06]"),
    (["--rho", "-1"], "rho: must be a number in [0, 1e+06]"),
    (["--rho", "1e308"], "rho: must be a number in [0, 1e+06], got 1e+308"),  # a return of -inf
    (["--plot", "out.txt"], "plot: out.txt: the file name must end in .png or .pdf or .svg"),
    (["--save", "log.txt"], "save: log.txt: the file name must end in .npz"),
    (["--seed", "-1"], "--seed: must be >= 0"),
    (["--data-seed", "1"], "data_seed: "),
])
def test_bad_input_gives_one_clear_line(capsys, dataset_file, args, needle):
    assert main(["evaluate", "--dataset", dataset_file, *args]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv,needle", [
    (["compare", "--policy", "periodic"], "policy: periodic is named 'periodic' like another policy"),
    (["compare", "--seeds", "3-1"], "seeds: the range 3-1 runs backwards"),
    (["compare", "--seeds", "0,-2"], "seeds: seeds are >= 0"),
    (["tune-threshold", "--target-rate", "nan"], "target_rate: must lie in (0, 1]"),
    (["collect", "--state-dim", "5000"], "state_dim: L + n = 5045 exceeds the 1200 samples"),
    (["bench", "episode", "--repeats", "0"], "--repeats: must be >= 1"),
    (["alive", "solver", "--timeout-s", "inf"], "--timeout-s: must be a number > 0 and <= 1e+06"),
    (["alive", "solver", "--timeout-s", "-1"], "--timeout-s: must be a number > 0 and <= 1e+06"),
    (["run", "--timeout-s", "1e20"], "--timeout-s: must be a number > 0 and <= 1e+06"),  # waits would overflow
    (["train-job", "--verdict-s", "1e7"], "--verdict-s: must be a number >= 0 and <= 1e+06"),
    (["train", "--algo", "ppo", "--rho", "1", "--steps", "20000000"], "steps: Input should be less than or equal"),
    (["compare", "--seeds", "0,1,0"], "seeds: seed(s) 0 given twice"),
    (["sweep", "--algos", "ppo,ppo"], "algos: 'ppo,ppo' names a value twice"),
    (["sweep", "--rhos", "1,1.0"], "rhos: '1,1.0' names a value twice"),
    (["sweep", "--rhos", "0.1,0.1000001"], "rhos: 0.1 and 0.1000001 would share the files of rho0.1"),
    (["sweep", "--rhos", "0.5,,1"], "rhos: '0.5,,1' has an empty item"),
    (["compare", "--threshold", "nan"], "--threshold: must be a number >= 0"),
    (["sweep", "--algos", "ppo,"], "algos: 'ppo,' has an empty item"),
    (["train", "--algo", "ppo", "--rho", "1", "--hyper", '{"actor_lr": 1e20}'],
     "hyper.actor_lr: Input should be less than or equal to 1"),
    (["sweep", "--eval-seeds", "3-1"], "eval_seeds: the range 3-1 runs backwards"),
    (["sweep", "--clarabel-seeds", "x"], "clarabel_seeds: 'x' is not a list"),
    (["figures", "--data-seed", "-1"], "--data-seed: must be >= 0"),
    (["figures", "--runs", "models", "--compare-rho", "7"], "compare_rho: no PPO run with rho=7"),
    (["figures", "--runs", "no-such-runs"], "runs: no-such-runs: no such directory"),
    (["train", "--algo", "ppo", "--rho", "1", "--seed", "-1"], "--seed: must be >= 0"),
    (["up", "--plot", "x.txt"], "plot: x.txt: the file name must end in"),
    (["up", "--policy", "foo"], "policy: 'foo' is neither"),
    (["up", "--reference", "file:no-such.csv"], "reference: no-such.csv: cannot read"),
    (["up", "--rate-hz", "0"], "--rate-hz: must be a number > 0 and <= 1e+06"),
    (["up", "--rho", "1e308"], "rho: must be a number in [0, 1e+06]"),  # before any service starts
    (["up", "--seed", "-1"], "--seed: must be >= 0"),
    (["up", "--dataset", "pyproject.toml", "--data-seed", "5"], "data_seed: pyproject.toml was collected"),
    (["bench", "loop", "--policy", "foo"], "policy: 'foo' is neither"),
    (["bench", "train", "--ablation", "-5"], "--ablation: must be >= 0"),
    (["run", "--rho", "nan"], "rho: Input should be a finite number"),
    (["run", "--require", "plant,bogus"], "--require: unknown service 'bogus'"),
    (["train-job", "--steps", "0"], "--steps: must be >= 1"),
    (["train-job", "--rho", "-1"], "rho: Input should be greater than or equal to 0"),
    (["train", "--algo", "ppo", "--rho", "1", "--seed", "4294967296"], "seed: Input should be less than or equal to"),
    (["sweep", "--seeds", "4294967296"], "seeds.0: Input should be less than or equal to 4294967295"),
    (["evaluate", "--plot", "/proc/etdeepc.png"], "plot: /proc/etdeepc.png: cannot write in /proc"),
])
def test_bad_input_is_refused_before_any_work(capsys, tmp_path, argv, needle):
    out = {"collect": ["--out", str(tmp_path / "d.npz")], "sweep": ["--out", str(tmp_path / "sweep")],
           "figures": ["--out", str(tmp_path / "figures")], "train": ["--out", str(tmp_path / "train")],
           "up": ["--out-dir", str(tmp_path / "up")]}.get(argv[0], [])
    # a small grid first (the case's own options override it): a check that regressed lets a short run through
    small = {"sweep": ["--algos", "ppo", "--rhos", "1", "--seeds", "0", "--steps", "200", "--jobs", "1",
                       "--eval-seeds", "0", "--clarabel-seeds", "none"]}.get(argv[0], [])
    assert main([argv[0], *small, *argv[1:], *out]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "d.npz").exists() and not list(tmp_path.glob("*/*"))


@pytest.mark.parametrize("argv", [["train", "--algo", "ppo", "--rho", "1"], ["sweep"], ["figures"]])
def test_an_output_directory_that_cannot_be_written_is_named_before_any_work(capsys, argv):
    assert main([*argv, "--out", "/proc/etdeepc"]) == 2  # not even root may write there
    err = capsys.readouterr().err
    assert err.startswith("etdeepc: error: out: /proc/etdeepc: cannot write there") and len(err.splitlines()) == 1


def test_up_refuses_the_directory_of_an_earlier_run_before_starting_anything(capsys, tmp_path):
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "agent.log").write_text("the earlier run's log")
    assert main(["up", "--out-dir", str(tmp_path)]) == 2
    assert "out_dir: " in capsys.readouterr().err
    assert (tmp_path / "logs" / "agent.log").read_text() == "the earlier run's log"
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["agent.log", "logs"]


def test_train_does_not_mix_a_new_run_into_an_old_one(capsys, tmp_path):
    (tmp_path / "config.json").write_text("{}")
    assert main(["train", "--algo", "ppo", "--rho", "1", "--steps", "200", "--out", str(tmp_path)]) == 2
    assert "out: " in capsys.readouterr().err and not (tmp_path / "curve.csv").exists()


def test_an_unreachable_target_rate_is_said_so(caplog, dataset_file):
    assert main(["tune-threshold", "--target-rate", "0.01", "--seeds", "0", "--steps", "60",
                 "--dataset", dataset_file]) == 0
    assert any("as close to the target" in r.message for r in caplog.records)


def test_the_per_step_log_is_the_file_named_with_its_provenance(capsys, dataset_file, tmp_path):
    log = tmp_path / "logs" / "run.npz"
    assert main(["evaluate", "--dataset", dataset_file, "--steps", "20", "--save", str(log), "--json"]) == 0
    assert _json_tail(capsys)["log"] == str(log)
    with np.load(log) as saved:
        record = json.loads(str(saved["record"]))
    assert record["steps"] == 20 and record["provenance"]["command"].startswith("etdeepc")


def test_the_per_step_log_never_replaces_a_data_set(capsys, dataset_file, tmp_path):
    before = Path(dataset_file).read_bytes()
    assert main(["evaluate", "--dataset", dataset_file, "--steps", "5", "--save", dataset_file]) == 2
    assert f"save: {dataset_file} is a data set (the --dataset of this run)" in capsys.readouterr().err
    other = tmp_path / "other.npz"
    other.write_bytes(before)
    assert main(["evaluate", "--dataset", dataset_file, "--steps", "5", "--save", str(other)]) == 2
    assert f"save: {other} is a data set; choose another file" in capsys.readouterr().err
    assert Path(dataset_file).read_bytes() == before == other.read_bytes()


def test_json_never_holds_nan(capsys):
    from services.cli.options import emit_json

    emit_json({"a": float("nan"), "b": [np.float64("inf"), 1.5], "c": {"d": np.array([np.nan, 2.0])}})
    assert json.loads(capsys.readouterr().out) == {"a": None, "b": [None, 1.5], "c": {"d": [None, 2.0]}}


def test_unreadable_dataset(capsys, tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_text("junk")
    assert main(["evaluate", "--dataset", str(junk)]) == 2
    assert "not a readable" in capsys.readouterr().err


def test_tune_threshold_hits_the_target(capsys, dataset_file):
    assert main(["tune-threshold", "--target-rate", "0.5", "--seeds", "0", "--steps", "120",
                 "--dataset", dataset_file, "--json"]) == 0
    record = _json_tail(capsys)
    assert abs(record["trigger_rate"] - 0.5) <= 0.03 and record["threshold_mm"] > 0


def test_compare_prints_a_table(capsys, dataset_file):
    assert main(["compare", "--seeds", "0,1", "--steps", "80", "--dataset", dataset_file, "--json"]) == 0
    record = _json_tail(capsys)
    assert set(record["policies"]) == {"periodic", "threshold:0.235"}
    assert all(len(v) == 2 for v in record["policies"].values())


def test_collect_writes_a_dataset(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["collect", "--seed", "2", "--json"]) == 0  # the default file is named by its seed
    record = _json_tail(capsys)
    assert record["persistently_exciting"] and record["hankel_rank"] == 270
    with np.load(tmp_path / "runs" / "dataset_seed2.npz") as saved:
        assert saved["u_steps"].shape == (1200, 3) and json.loads(str(saved["meta"]))["seed"] == 2
    saved = tmp_path / "runs" / "dataset_seed2.npz"
    written = saved.stat().st_mtime_ns
    assert main(["collect", "--seed", "2"]) == 2  # never over an existing data set
    assert "out: " in capsys.readouterr().err and saved.stat().st_mtime_ns == written


def test_console_script_help_and_error_path():
    exe = [sys.executable, "-m", "services.cli.main"]
    assert subprocess.run([*exe, "bench", "--help"], capture_output=True).returncode == 0
    done = subprocess.run([*exe, "evaluate", "--reference", "file:/nonexistent.csv"], capture_output=True, text=True)
    assert done.returncode == 2 and "cannot read reference file" in done.stderr and "Traceback" not in done.stderr


def test_a_file_that_is_not_a_recording_is_named(capsys, tmp_path):
    fake = tmp_path / "notes.mcap"
    fake.write_text("x_mm,y_mm\n1,2\n")
    assert main(["mcap", "summary", str(fake), "--json"]) == 2
    assert f"{fake}: not an MCAP file" in capsys.readouterr().err


def _episode_recording(path, steps: int = 40, chunk_size_bytes: int = 1024, summary: bool = True):
    """A finished recording of one lockstep episode (id 7): decisions, tip poses, summary (unless not
    ``summary``: the agent was stopped during the episode, the recorder after it)."""
    from shared.codec import encode
    from shared.messages import EpisodeSummary, TipPose, TriggerDecision
    from shared.recording import RecordingWriter
    from shared.topics import DECISION, EPISODE, TIP

    writer = RecordingWriter(path, chunk_size_bytes, metadata={"versions": json.dumps({"numpy": "2.4.6"})})
    for t in range(steps):
        writer.write(DECISION.key(), encode(TriggerDecision(
            episode=7, step=t, policy="threshold:0.3", proposed=t % 3 == 0, solve=t % 3 == 0, reason="policy",
            buffer_left=0, motor_steps=(t, 0.0, 0.0), ref_mm=(1.0, 0.0, -93.0))), 10 * t)
        writer.write(TIP.key(), encode(TipPose(episode=7, step=t, x_mm=1.0 - 0.5 ** t, y_mm=0.0, z_mm=-93.0)),
                     10 * t + 1)
    if summary:
        writer.write(EPISODE.key(), encode(EpisodeSummary(
            episode=7, policy="threshold:0.3", reference="circle", seed=0, rho=1.0, clock="lockstep", steps=steps,
            rmse_mm=0.0, rmse_full_mm=0.0, trigger_rate=0.3, decision_time_s=0.0, return_=0.0, solves=14,
            solve_failures=0, wall_time_s=1.0)), 10 * steps)
    writer.close()
    return path


def _overwrite(path, at: int, noise: bytes):
    data = bytearray(path.read_bytes())
    data[at:at + len(noise)] = noise
    path.write_bytes(bytes(data))
    return path


def test_mcap_summary_names_the_damage_and_reports_what_is_readable(capsys, caplog, tmp_path):
    import random

    path = _episode_recording(tmp_path / "r.mcap")
    _overwrite(path, path.stat().st_size // 2, random.Random(4).randbytes(400))
    assert main(["mcap", "summary", str(path), "--json"]) == 0
    record = _json_tail(capsys)
    assert not record["complete"] and record["finished"] and record["damaged"][0].startswith("byte ~")
    assert record["messages"] + sum(record["missing"].values()) == 81
    assert f"{path} is damaged: byte ~" in caplog.text
    assert record["metadata"]["etdeepc"]["versions"] == {"numpy": "2.4.6"}  # decoded, not a string in a string


def test_mcap_plot_says_an_episode_cut_short_by_a_damaged_message(capsys, caplog, tmp_path):
    path = _episode_recording(tmp_path / "r.mcap")
    at = path.read_bytes().index(b'"episode":7,"step":25,"policy"')
    _overwrite(path, at + 8, b"?")  # one byte of the decision of step 25: still MCAP, no longer JSON
    assert main(["mcap", "plot", str(path), "--json", "--out", str(tmp_path / "p.png")]) == 0
    record = _json_tail(capsys)
    assert record["steps"] == 25 and not record["episode_complete"] and record["damaged"]
    assert any("cut short: step 25 has no decision" in p and "of 40" in p for p in record["problems"])
    assert "1 message does not decode" in caplog.text and "cut short" in caplog.text
    assert main(["mcap", "summary", str(path), "--json"]) == 0
    record = _json_tail(capsys)
    assert not record["complete"] and record["undecodable"] == {"softarm/arm0/agent/decision": 1}


def test_mcap_plot_of_a_recording_stopped_during_its_episode(capsys, caplog, tmp_path):
    path = _episode_recording(tmp_path / "r.mcap")
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])  # a killed recorder: no summary message, no footer
    assert main(["mcap", "plot", str(cut), "--json", "--out", str(tmp_path / "p.png")]) == 0
    record = _json_tail(capsys)
    assert 0 < record["steps"] < 40 and not record["episode_complete"] and record["damaged"] == []
    assert record["problems"] == [f"episode 7 has no summary: the file ends (recorder killed?) during the episode; "
                                  f"the log covers steps 0-{record['steps'] - 1}"]
    assert "is unfinished (recorder killed?)" in caplog.text and "damaged" not in caplog.text
    assert main(["mcap", "plot", str(path), "--json", "--out", str(tmp_path / "p.png")]) == 0
    whole = _json_tail(capsys)
    assert whole["steps"] == 40 and whole["episode_complete"] and whole["problems"] == []


def test_mcap_summary_names_an_episode_the_recording_holds_only_the_start_of(capsys, caplog, tmp_path):
    whole = _episode_recording(tmp_path / "whole.mcap")
    assert main(["mcap", "summary", str(whole), "--json"]) == 0
    assert _json_tail(capsys)["unsummarised"] == [] and "no summary" not in caplog.text
    stopped = _episode_recording(tmp_path / "stopped.mcap", steps=18, summary=False)
    assert main(["mcap", "summary", str(stopped), "--json"]) == 0
    record = _json_tail(capsys)
    assert record["finished"] and record["episodes"] == [7] and record["unsummarised"] == [7]
    assert "episode(s) 7 have no summary" in caplog.text
    assert main(["mcap", "summary", str(stopped)]) == 0
    assert "episodes: 7 (no summary)" in capsys.readouterr().out


def test_mcap_summary_of_a_directory_says_so(capsys, tmp_path):
    assert main(["mcap", "summary", str(tmp_path)]) == 2
    assert f"etdeepc: error: {tmp_path}: is a directory" in capsys.readouterr().err


def test_mcap_commands_on_a_damaged_file_print_no_traceback(tmp_path):
    import random

    path = _episode_recording(tmp_path / "r.mcap", chunk_size_bytes=32 * 1024)  # one chunk, as the recorder's
    _overwrite(path, path.stat().st_size // 2, random.Random(0).randbytes(400))  # a length inside it: ~2**63 bytes
    exe = [sys.executable, "-m", "services.cli.main", "mcap"]
    for action in (["summary"], ["plot", "--out", str(tmp_path / "p.png")]):
        done = subprocess.run([*exe, *action, str(path)], capture_output=True, text=True)
        assert done.returncode == 0 and "is damaged" in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_a_cached_baseline_matches_its_target_to_rounding(tmp_path):
    from services.cli.sweep import _cached

    path = tmp_path / "threshold_rho1.json"
    path.write_text(json.dumps({"target_rate": 0.39980000000000004, "seeds": [0, 1], "data_seed": 0}))
    assert _cached(path, target_rate=0.3998, seeds=[0, 1], data_seed=0) is not None  # another summation order
    assert _cached(path, target_rate=0.40, seeds=[0, 1], data_seed=0) is None
    assert _cached(path, target_rate=0.3998, seeds=[0, 2], data_seed=0) is None


def test_after_a_lost_query_run_takes_only_a_summary_that_can_be_its_episodes():
    """A replayed summary, an earlier episode or another client's ends while `run` waits on
    agent/episode: only one with the request's fields, begun after the request, is taken."""
    import time

    from services.cli.run_episode import may_answer
    from shared.messages import EpisodeRequest, EpisodeSummary

    def summary(**fields) -> EpisodeSummary:
        base = {"policy": "periodic", "reference": "circle", "seed": 3, "rho": 1.0, "clock": "lockstep",
                "steps": 50, "rmse_mm": 0.2, "rmse_full_mm": 0.3, "trigger_rate": 1.0, "decision_time_s": 0.01,
                "return": -9.0, "solves": 50, "solve_failures": 0, "wall_time_s": 0.5}
        return EpisodeSummary.model_validate(base | fields)

    accept = may_answer(EpisodeRequest(steps=50, seed=3, policy="models/x.zip"), time.monotonic() - 2.0)
    assert accept(summary())
    assert not accept(summary(steps=200))  # another client's episode
    assert not accept(summary(seed=4))
    assert not accept(summary(wall_time_s=30.0))  # begun long before the request: an earlier one, or replayed
    assert may_answer(EpisodeRequest(), time.monotonic())(summary(steps=200, seed=None))  # nothing to tell apart


def test_up_gives_the_agent_its_lockstep_deadline_and_leaves_the_wall_clock_one_to_it(tmp_path):
    import argparse

    from services.cli.up import UP_LOCKSTEP_DEADLINE_S, service_args

    def agent_argv(clock: str, deadline: float | None) -> list[str]:
        args = argparse.Namespace(dataset=None, data_seed=None, clock=clock, rate_hz=4.0, backend="fast",
                                  policy="periodic", solve_deadline_s=deadline, trainer=False)
        return service_args(args, "tcp/127.0.0.1:1", tmp_path)["agent"]

    assert agent_argv("lockstep", None)[-2:] == ["--solve-deadline-s", str(UP_LOCKSTEP_DEADLINE_S)]
    assert "--solve-deadline-s" not in agent_argv("wallclock", None)  # the agent's default fits the period
    assert agent_argv("wallclock", 0.05)[-2:] == ["--solve-deadline-s", "0.05"]


def test_a_bench_record_without_a_start_reading_has_no_steal_fraction(capsys):
    import argparse

    from services.cli.bench import _report

    _report({"p50_ms": 1.0}, argparse.Namespace(json=True))  # a command that took no start reading
    assert _json_tail(capsys)["host_steal_fraction"] is None


def test_compare_tells_a_rule_given_twice_from_two_files_of_one_name(capsys, tmp_path):
    import shutil

    committed = Path(__file__).parents[2] / "models" / "ppo_rho1_seed0" / "policy.zip"
    assert main(["compare", "--policy", "periodic"]) == 2
    assert "(compare already has periodic and --threshold's rule; give --policy only policy files)" in \
        capsys.readouterr().err
    copy = tmp_path / "ppo_rho1_seed0" / "policy.zip"  # named after its directory, as the committed one
    copy.parent.mkdir()
    shutil.copy(committed, copy)
    assert main(["compare", "--policy", str(committed), "--policy", str(copy)]) == 2
    assert "(copy or rename its file to tell them apart)" in capsys.readouterr().err


def test_mcap_summary_counts_the_readable_messages_it_warns_about(capsys, caplog, tmp_path):
    path = _episode_recording(tmp_path / "r.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert main(["mcap", "summary", str(cut), "--json"]) == 0
    record = _json_tail(capsys)
    assert f"is unfinished (recorder killed?): showing its {record['messages']} readable messages" in caplog.text
    assert record["messages"] > 0
