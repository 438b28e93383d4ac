"""The trainer on the bus: a job against the remote solver, its progress, and a live policy switch."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
from pathlib import Path

import pytest

pytest.importorskip("shared.rl.training")

from services.trainer.service import Trainer, TrainerSettings
from services.trainer.service import run as run_trainer
from shared.codec import RemoteError
from shared.messages import EpisodeRequest, TrainRequest
from shared.policy_swap import sha256_of
from shared.topics import ERRORS, POLICY, POLICY_STATUS, PROGRESS, RUN, TRAIN
from tests.integration.conftest import settings_for, start_loop_services


def test_training_job_announces_a_policy_the_running_agent_switches_to(services, bus, bus_config, dataset_file,
                                                                       tmp_path):
    start_loop_services(services, bus_config, dataset_file)
    services(run_trainer, settings_for(TrainerSettings, bus_config, out_dir=tmp_path / "jobs"), "trainer")
    progress, announced, statuses = bus.fifo(PROGRESS), bus.fifo(POLICY), bus.fifo(POLICY_STATUS)
    bus.wait_alive(["plant", "mocap", "solver", "agent", "trainer"], 60)
    run = bus.client(RUN, 60)
    assert run.call(EpisodeRequest(steps=5)).policy == "periodic"

    train = bus.client(TRAIN, 30)
    errors = bus.fifo(ERRORS["trainer"])
    with pytest.raises(RemoteError) as info:
        train.call(TrainRequest(algorithm="sac", steps=100))
    assert info.value.reply.kind == "input" and info.value.reply.field == "algorithm"
    reported = errors.recv(10)  # as every rejected request: on the service's error key too
    assert reported is not None and reported.kind == "input" and reported.key.endswith("trainer/train")
    assert reported.message.startswith("algorithm: ")
    accepted = train.call(TrainRequest(algorithm="ppo", rho=0.5, seed=0, steps=200, remote_solver=True))
    with pytest.raises(RemoteError) as info:
        train.call(TrainRequest(algorithm="dqn", steps=200))
    assert info.value.reply.kind == "busy"

    announcement = announced.recv(180)
    assert announcement is not None and announcement.job_id == accepted.job_id
    assert announcement.sha256 == sha256_of(announcement.path)
    reports = []
    while (report := progress.recv(5)) is not None and not report.done:
        reports.append(report)
    assert report is not None and report.done and report.error is None
    assert reports and reports[-1].step <= reports[-1].total_steps == 200
    verdict = statuses.recv(60)
    assert verdict.accepted, verdict.reason
    assert run.call(EpisodeRequest(steps=5)).policy.startswith("ppo:")  # switched without a restart


def test_stopping_the_trainer_cancels_a_job_and_reports_how_far_it_got(services, bus, bus_config, tmp_path, caplog):
    trainer = services(run_trainer, settings_for(TrainerSettings, bus_config, out_dir=tmp_path / "jobs"), "trainer")
    progress = bus.fifo(PROGRESS)
    bus.wait_alive(["trainer"], 60)
    accepted = bus.client(TRAIN, 30).call(TrainRequest(algorithm="ppo", rho=0.5, seed=0, steps=50_000))
    first = progress.recv(120)
    assert first is not None and first.job_id == accepted.job_id and first.step > 0
    trainer.stop(60)
    reports = [first]
    while (report := progress.recv(5)) is not None:
        reports.append(report)
    last = reports[-1]
    assert last.done and last.error.startswith("cancelled: ") and last.step >= first.step > 0
    stopped = json.loads((tmp_path / "jobs" / accepted.job_id / "interrupted.json").read_text())
    assert last.step == stopped["steps_run"]  # where it stopped, not its last report 100 steps before
    assert not [r for r in caplog.records if r.levelname == "ERROR"]  # a cancel is not a failure


def _finished(progress, job_id: str, timeout_s: float):
    """The last report of job ``job_id`` (``done`` set), skipping every other report."""
    report = progress.recv_where(lambda r: r.job_id == job_id and r.done, timeout_s)
    assert report is not None, f"{job_id} did not finish within {timeout_s} s"
    return report


def _weights(policy: Path) -> dict:
    from shared.rl.policy_io import load_model

    return load_model(policy)[0].policy.state_dict()


def test_a_seed_gives_the_same_policy_alone_and_beside_another_job(services, bus, bus_config, tmp_path):
    """Each job has its own process: another job training beside it draws on its own random generators."""
    import torch

    settings = settings_for(TrainerSettings, bus_config, out_dir=tmp_path / "jobs", max_jobs=2)
    services(run_trainer, settings, "trainer")
    progress = bus.fifo(PROGRESS)
    bus.wait_alive(["trainer"], 60)
    train = bus.client(TRAIN, 30)
    job = TrainRequest(algorithm="ppo", rho=0.5, seed=0, steps=400)
    alone = train.call(job)
    assert _finished(progress, alone.job_id, 180).error is None
    other = train.call(TrainRequest(algorithm="ppo", rho=0.5, seed=1, steps=50_000))  # runs past the next job
    assert progress.recv_where(lambda r: r.job_id == other.job_id and not r.done, 120) is not None
    beside = train.call(job)
    assert _finished(progress, beside.job_id, 180).error is None
    assert progress.recv_where(lambda r: r.job_id == other.job_id and not r.done, 60) is not None  # still training

    runs = [Path(alone.out_dir), Path(beside.out_dir)]
    assert (runs[0] / "curve.csv").read_text() == (runs[1] / "curve.csv").read_text()
    first, second = (_weights(run / "policy.zip") for run in runs)
    assert first.keys() == second.keys()
    assert all(torch.equal(first[name], second[name]) for name in first)


def test_a_job_whose_process_dies_fails_with_its_exit_code_and_the_trainer_keeps_serving(services, bus, bus_config,
                                                                                          tmp_path):
    services(run_trainer, settings_for(TrainerSettings, bus_config, out_dir=tmp_path / "jobs"), "trainer")
    progress, announced = bus.fifo(PROGRESS), bus.fifo(POLICY)
    bus.wait_alive(["trainer"], 60)
    train = bus.client(TRAIN, 30)
    doomed = train.call(TrainRequest(algorithm="ppo", rho=0.5, seed=0, steps=50_000))
    first = progress.recv_where(lambda r: r.job_id == doomed.job_id, 120)
    assert first is not None and not first.done and first.step > 0
    (process,) = [p for p in multiprocessing.active_children() if p.name == doomed.job_id]
    os.kill(process.pid, signal.SIGKILL)
    last = _finished(progress, doomed.job_id, 60)
    assert last.error == "JobProcessError: the job's process was killed by SIGKILL (exit code -9)", last
    assert last.step >= first.step

    after = train.call(TrainRequest(algorithm="ppo", rho=0.5, seed=0, steps=200))  # the trainer still serves
    assert _finished(progress, after.job_id, 180).error is None
    announcement = announced.recv(10)
    assert announcement is not None and announcement.job_id == after.job_id  # nothing for the killed job


class _Sink:
    """A publisher that keeps what is put."""

    def __init__(self) -> None:
        self.messages = []

    def put(self, message) -> None:
        self.messages.append(message)


def test_a_remote_solver_job_whose_solver_dies_fails_and_announces_nothing(tmp_path):
    from shared.controller import default_controller
    from shared.remote_solve import answer
    from shared.rl.training import TrainConfig

    solver = default_controller().solver

    class DyingSolver:  # answers the first 150 solves, then nobody is there
        calls = 0

        def call(self, request):
            self.calls += 1
            if self.calls > 150:
                raise TimeoutError("solver/solve: no queryable answered")
            return answer(solver, request, "solver-a")

    progress, policies = _Sink(), _Sink()
    trainer = Trainer(TrainerSettings(out_dir=tmp_path), progress, policies, DyingSolver())
    job = TrainRequest(algorithm="ppo", rho=0.5, seed=0, steps=1000, remote_solver=True)
    config = TrainConfig(algo="ppo", rho=0.5, seed=0, steps=1000)
    trainer.train("job-1", job, config, tmp_path / "job-1")
    last = progress.messages[-1]
    assert last.done and (last.error or "").startswith("SolverLostError: ") and last.step < 1000, last
    assert not policies.messages  # a policy trained without DeePC is never offered to an agent


def test_a_remote_solver_job_rides_out_solves_that_fail_now_and_then(tmp_path):
    """Only failures in a row mean the solver is gone: one every other solve is a flaky link, and the job goes on."""
    from shared.controller import default_controller
    from shared.remote_solve import answer
    from shared.rl.training import TrainConfig

    solver = default_controller().solver

    class FlakySolver:  # every other solve times out; the loop solves again at the next step
        calls = 0

        def call(self, request):
            self.calls += 1
            if self.calls % 2:
                raise TimeoutError("solver/solve: no reply within 1 s")
            return answer(solver, request, "solver-a")

    progress, policies, flaky = _Sink(), _Sink(), FlakySolver()
    trainer = Trainer(TrainerSettings(out_dir=tmp_path, max_solve_failures=2), progress, policies, flaky)
    job = TrainRequest(algorithm="ppo", rho=0.5, seed=1, steps=200, remote_solver=True)
    config = TrainConfig(algo="ppo", rho=0.5, seed=1, steps=200, episode_steps=50, selection="last")
    trainer.train("job-1", job, config, tmp_path / "job-1")
    last = progress.messages[-1]
    assert last.done and last.error is None and last.step == 200, last
    assert flaky.calls > 100  # half of them failed, never two in a row
    (announcement,) = policies.messages
    assert (announcement.job_id, announcement.algorithm, announcement.rho) == ("job-1", "ppo", 0.5)
    assert announcement.seed == 1 and announcement.steps == 200
    assert announcement.sha256 == sha256_of(announcement.path)
