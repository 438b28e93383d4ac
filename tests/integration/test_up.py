"""`etdeepc up` end to end (real processes), and the `mcap` commands on its recording."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services.cli.evaluate import REPORTED
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.dataset import Dataset
from shared.episode import run_episode
from shared.policy_spec import parse_policy
from shared.references import circle

ROOT = Path(__file__).resolve().parents[2]
ETDEEPC = [sys.executable, "-m", "services.cli.main"]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def gone(pids: dict[str, int], timeout_s: float = 5.0) -> list[str]:
    """Names of the processes still running after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(alive(p) for p in pids.values()):
        time.sleep(0.05)
    return [name for name, pid in pids.items() if alive(pid)]


def test_up_runs_the_circle_like_evaluate_and_stops_everything(tmp_path, dataset_file, controller):
    run_dir = tmp_path / "run"
    done = subprocess.run([*ETDEEPC, "up", "--steps", "40", "--seed", "1", "--policy", "threshold:0.2",
                           "--dataset", str(dataset_file), "--out-dir", str(run_dir), "--json"],
                          cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    record = json.loads(done.stdout.strip().splitlines()[-1])
    assert set(REPORTED) | {"mcap"} <= set(record)
    assert record["rmse_window_steps"] == 40  # shorter than the 144-step window: all of them, as evaluate says
    assert "fewer than the 144-step RMSE window" in done.stderr
    assert not gone(json.loads((run_dir / "services.json").read_text())["pids"])
    assert {"plant", "mocap", "solver", "agent", "recorder"} <= set(record["services"])
    assert all(code == 0 for code in record["exit_codes"].values()), record["exit_codes"]
    assert json.loads((run_dir / "result.json").read_text()) == record  # kept beside the recording
    assert record["provenance"]["seed"] == 1 and record["provenance"]["command"].startswith("etdeepc up")

    local = run_episode(SimArm(ArmParams(), seed=1), controller.loop(), parse_policy("threshold:0.2"),
                        circle(ArmParams(), 40), rho=0.5, seed=1).metrics()
    for key in ("rmse_mm", "rmse_full_mm", "trigger_rate", "return", "steps"):
        assert record[key] == pytest.approx(local[key], abs=1e-9), key

    summary = subprocess.run([*ETDEEPC, "mcap", "summary", record["mcap"], "--json"], cwd=ROOT, capture_output=True,
                             text=True, timeout=60)
    counts = json.loads(summary.stdout.strip().splitlines()[-1])
    assert counts["complete"] and counts["per_key"]["softarm/arm0/agent/decision"] == 40
    assert counts["per_key"]["softarm/arm0/mocap/tip"] == 41 and counts["duration_s"] > 0
    plot = tmp_path / "replot.png"
    replot = subprocess.run([*ETDEEPC, "mcap", "plot", record["mcap"], "--out", str(plot), "--json"], cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    assert json.loads(replot.stdout.strip().splitlines()[-1])["rmse_mm"] == pytest.approx(record["rmse_mm"], abs=1e-12)
    assert plot.stat().st_size > 10_000 and Path(record["plot"]).stat().st_size > 10_000


def test_up_stops_every_child_on_ctrl_c(tmp_path, dataset_file):
    run_dir = tmp_path / "run"
    up = subprocess.Popen([*ETDEEPC, "up", "--steps", "100000", "--no-trainer", "--dataset", str(dataset_file),
                           "--out-dir", str(run_dir)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True)
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "recording.mcap").exists() and time.monotonic() < deadline:
            time.sleep(0.1)  # the recorder is up; the others are starting or running
        pids = json.loads((run_dir / "services.json").read_text())["pids"]
        time.sleep(1.0)
        up.send_signal(signal.SIGINT)
        _, err = up.communicate(timeout=60)
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 130, err[-2000:]
    assert not gone(pids), f"left running after Ctrl-C: {gone(pids)}"


def test_up_reports_a_service_that_fails_to_start(tmp_path, dataset):
    run_dir, short = tmp_path / "run", tmp_path / "short.npz"
    # a readable data set, so up starts the services, but too short for the solver's Hankel matrix
    Dataset(dataset.u_steps[:30], dataset.y_mm[:30], dataset.meta).save(short)
    done = subprocess.run([*ETDEEPC, "up", "--no-trainer", "--dataset", str(short), "--out-dir", str(run_dir)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "solver exited with status 2" in done.stderr and f"(data set {short})" in done.stderr
    assert not gone(json.loads((run_dir / "services.json").read_text())["pids"])


def test_up_names_an_unreadable_data_set_before_starting_any_service(tmp_path):
    run_dir, junk = tmp_path / "run", tmp_path / "junk.npz"
    junk.write_bytes(b"not a data set")
    done = subprocess.run([*ETDEEPC, "up", "--no-trainer", "--dataset", str(junk), "--out-dir", str(run_dir)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and f"{junk}: not a readable etdeepc data set" in done.stderr
    assert not run_dir.exists()  # bad input leaves no run directory behind


@pytest.mark.parametrize(("options", "message"), [
    (["--arm", "serial-twin", "--clock", "lockstep"], "clock: the serial twin runs on a wall clock"),
    (["--stepper-accel-steps-s2", "100"], "stepper_accel_steps_s2: the stepper limits are the serial twin's")])
def test_up_refuses_what_the_serial_twin_does_not_fit_before_starting_any_service(tmp_path, options, message):
    run_dir = tmp_path / "run"
    done = subprocess.run([*ETDEEPC, "up", *options, "--out-dir", str(run_dir)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and message in done.stderr
    assert not run_dir.exists()


def test_runs_started_in_the_same_second_get_directories_of_their_own(tmp_path):
    from services.cli.up import new_run_dir

    made = [new_run_dir(tmp_path / "runs", "up-20261220T042055Z") for _ in range(3)]
    assert [p.name for p in made] == ["up-20261220T042055Z", "up-20261220T042055Z-2", "up-20261220T042055Z-3"]
    assert all(p.is_dir() for p in made)


def test_up_names_the_episode_timeout_it_ran_out_of(tmp_path, dataset_file):
    run_dir = tmp_path / "run"
    done = subprocess.run([*ETDEEPC, "up", "--no-trainer", "--steps", "5000", "--episode-timeout-s", "0.5",
                           "--dataset", str(dataset_file), "--out-dir", str(run_dir)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "the episode did not end within --episode-timeout-s 0.5 s" in done.stderr
    assert not gone(json.loads((run_dir / "services.json").read_text())["pids"])


def test_up_runs_the_hardware_path_against_the_arm_stand_in(tmp_path, dataset_file):
    from shared.messages import ArmCommand, ArmState, TipPose
    from shared.recorded_episode import rebuild_episode
    from shared.recording_read import read_recording

    run_dir = tmp_path / "run"
    done = subprocess.run([*ETDEEPC, "up", "--arm", "serial-twin", "--steps", "16", "--no-trainer",
                           "--dataset", str(dataset_file), "--out-dir", str(run_dir), "--json"],
                          cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    record = json.loads(done.stdout.strip().splitlines()[-1])
    assert record["clock"] == "wallclock" and record["solve_failures"] == 0 and record["steps"] == 16
    assert set(record["exit_codes"]) == {"hwtwin", "plant", "mocap", "solver", "agent", "recorder"}
    assert set(record["exit_codes"].values()) == {0}
    by_key: dict[str, list] = {}
    for message in read_recording(Path(record["mcap"])).messages:
        by_key.setdefault(message.key.split("/", 2)[-1], []).append(message)  # softarm/<arm>/<path>
    poses = [TipPose.model_validate_json(m.data) for m in by_key["mocap/tip"]]
    states = [ArmState.model_validate_json(m.data) for m in by_key["plant/state"]]
    commands = {c.step: c for c in (ArmCommand.model_validate_json(m.data) for m in by_key["plant/command"])}
    assert {p.source for p in poses} == {"natnet"} and len(poses) > 3 * 16  # 120 Hz frames, not one per step
    episode = next(s.episode for s in states if s.step == -1)  # the reset's
    assert {p.step for p in poses if p.episode == episode} >= set(range(16))  # labelled by the states
    assert all(s.sim_tip_mm is None for s in states)  # the serial bridge measures no tip
    answers = {s.step: s for s in states if s.step >= 0 and s.episode == episode}
    assert set(answers) == set(range(16))
    for step, state in answers.items():  # the board echoed each command, rounded to whole steps
        assert list(state.motor_steps) == [float(round(v)) for v in commands[step].motor_steps]
    log = (run_dir / "logs" / "hwtwin.log").read_text()
    assert "firmware twin on /dev/pts/" in log and "NatNet frames" in log
    rebuilt, _ = rebuild_episode(read_recording(Path(record["mcap"])))  # the steppers carried the tip to the circle
    start = np.array([0.0, 0.0, -ArmParams().module.length_mm])
    assert np.linalg.norm(rebuilt.reference[-1] - start) > 30
    assert np.linalg.norm(rebuilt.y_mm[-1] - rebuilt.reference[-1]) < 10  # 4.4 mm after 4 s here
