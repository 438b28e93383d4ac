"""`etdeepc run` and `etdeepc train-job` against services on a real router: what they print, the
errors they name and their exit statuses, and what their sessions reject; and `etdeepc --version`."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import threading
import time
import tomllib
from pathlib import Path

import pytest

from services.agent.service import AgentSettings
from services.agent.service import run as run_agent
from services.cli.main import main
from services.cli.remote import open_session
from services.cli.train_job import agent_verdict, verdict_line
from services.trainer.service import TrainerSettings
from services.trainer.service import run as run_trainer
from shared.bus import Bus
from shared.codec import encoding_of
from shared.messages import EpisodeSummary, PolicyStatus, TrainProgress
from shared.policy_swap import sha256_of
from shared.topics import CLI, EPISODE, ERRORS, POLICY, POLICY_STATUS, PROGRESS, RUN, SERVICES
from tests.integration.conftest import free_port, settings_for, start_loop_services

LOOP = ["plant", "mocap", "solver", "agent"]


def _out_lines(capsys) -> tuple[list[str], str]:
    captured = capsys.readouterr()
    return captured.out.strip().splitlines(), captured.err.strip()


def _one_error_line(err: str, *needles: str) -> None:
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("etdeepc: error: ") and all(needle in err for needle in needles), err


def test_run_prints_the_summary_the_agent_publishes(services, bus, bus_config, endpoint, dataset_file, capsys):
    start_loop_services(services, bus_config, dataset_file)
    episodes = bus.fifo(EPISODE)
    bus.wait_alive(LOOP, 30)
    assert main(["run", "--connect", endpoint, "--steps", "30", "--seed", "1", "--rho", "1", "--json"]) == 0
    out, _ = _out_lines(capsys)
    record = json.loads(out[-1])
    published = episodes.recv(10)
    assert published is not None and record["rmse_mm"] == published.rmse_mm > 0
    assert EpisodeSummary.model_validate(record) == published  # every field, "return" spelt as the model spells it
    assert (record["steps"], record["seed"], record["rho"], record["policy"]) == (30, 1, 1.0, "periodic")

    assert main(["run", "--connect", endpoint, "--steps", "3"]) == 0  # unset fields: the agent's settings
    out, _ = _out_lines(capsys)
    summary = episodes.recv(10)
    assert len(out) == 1 and out[0].startswith(f"episode {summary.episode}: periodic on circle (lockstep, seed 0")
    assert f"rmse_mm={summary.rmse_mm:.4g}" in out[0] and "steps=3" in out[0] and "return=" in out[0]


def test_run_names_the_field_the_agent_refuses(services, bus, bus_config, endpoint, dataset_file, capsys):
    start_loop_services(services, bus_config, dataset_file)
    bus.wait_alive(LOOP, 30)
    assert main(["run", "--connect", endpoint, "--policy", "sometimes"]) == 2
    _one_error_line(capsys.readouterr().err, "run: the agent answered with an input error: policy: ")
    assert main(["run", "--connect", endpoint, "--reference", "square"]) == 2
    _one_error_line(capsys.readouterr().err, "input error: reference: ")
    assert main(["run", "--connect", endpoint, "--steps", "100001"]) == 2  # refused here, before the bus
    _one_error_line(capsys.readouterr().err, "steps: ", "100000")
    assert main(["run", "--connect", endpoint, "--steps", "4", "--json"]) == 0  # the agent is still serving
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["steps"] == 4


def test_run_without_an_agent_or_a_router_says_so(endpoint, capsys):
    assert main(["run", "--connect", endpoint, "--wait-s", "0.5"]) == 3
    _one_error_line(capsys.readouterr().err, "run: the agent is not alive after 0.5 s", "alive/agent")
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    assert main(["run", "--connect", nowhere, "--wait-s", "0.5"]) == 2
    _one_error_line(capsys.readouterr().err, "run: cannot open a client session connecting to", nowhere)


def test_run_names_an_agent_that_went_away_mid_episode(bus_config, endpoint, capsys):
    agent = Bus(bus_config, "agent")
    agent.serve(RUN)  # takes the request and never answers
    agent.declare_alive()
    threading.Timer(1.0, agent.close).start()
    assert main(["run", "--connect", endpoint, "--require", "", "--timeout-s", "60", "--wait-s", "2"]) == 3
    _one_error_line(capsys.readouterr().err, "agent/run: no queryable answered after ",
                    "before --timeout-s: the agent or the router went away")


def test_after_a_lost_query_run_waits_past_a_summary_that_is_not_its_episodes(bus, bus_config):
    """Another client's episode ends first (another seed): `run` prints the one it asked for."""
    from services.cli.run_episode import summary_after_a_lost_query
    from shared.messages import EpisodeRequest

    def summary(seed: int) -> EpisodeSummary:
        return EpisodeSummary(policy="periodic", reference="circle", seed=seed, rho=0.5, clock="lockstep", steps=20,
                              rmse_mm=0.2, rmse_full_mm=0.3, trigger_rate=1.0, decision_time_s=0.01, return_=-9.0,
                              solves=20, solve_failures=0, wall_time_s=0.1)

    summaries = bus.fifo(EPISODE)
    with Bus(bus_config, "trainer") as agent_side:
        episodes = agent_side.publisher(EPISODE)
        assert episodes.wait_for_subscribers(5)
        sent_at = time.monotonic()
        episodes.put(summary(seed=4))
        episodes.put(summary(seed=3))
        got = summary_after_a_lost_query(bus, summaries, EpisodeRequest(steps=20, seed=3), sent_at, 10, 10)
    assert got is not None and got.seed == 3


def test_train_job_follows_its_progress_to_the_announced_policy(services, bus, bus_config, endpoint, tmp_path,
                                                                 capsys):
    pytest.importorskip("shared.rl.training")
    trainer = services(run_trainer, settings_for(TrainerSettings, bus_config, out_dir=tmp_path / "jobs"), "trainer")
    announced = bus.fifo(POLICY)
    assert main(["train-job", "--connect", endpoint, "--algorithm", "sac", "--steps", "200"]) == 2
    _one_error_line(capsys.readouterr().err, "train-job: the trainer answered with an input error: algorithm: ")

    assert main(["train-job", "--connect", endpoint, "--algo", "ppo", "--rho", "1", "--steps", "200", "--json"]) == 0
    out, _ = _out_lines(capsys)
    record = json.loads(out[-1])
    assert out[0] == f"job {record['job_id']}: writing to {record['out_dir']}"
    assert record["sha256"] == sha256_of(record["path"]) and Path(record["path"]).parent == Path(record["out_dir"])
    assert (record["algorithm"], record["rho"], record["seed"], record["steps"]) == ("ppo", 1.0, 0, 200)
    assert record["agent"] == {"alive": False, "accepted": None, "active_policy": None, "reason": None}
    announcement = announced.recv(10)
    assert announcement is not None and (announcement.job_id, announcement.path) == (record["job_id"], record["path"])

    assert main(["train-job", "--connect", endpoint, "--steps", "50000", "--no-wait"]) == 0
    out, _ = _out_lines(capsys)
    assert len(out) == 1 and out[0].startswith("job ppo-rho0.5-seed0-")
    assert main(["train-job", "--connect", endpoint, "--steps", "200"]) == 2  # one job at a time (max_jobs 1)
    _one_error_line(capsys.readouterr().err, "the trainer answered with a busy error: 1 job(s) running: ")
    trainer.stop(60)  # cancels the long job


def test_train_job_reports_what_a_running_agent_made_of_the_policy(services, bus_config, endpoint, tmp_path,
                                                                     capsys):
    pytest.importorskip("shared.rl.training")
    services(run_trainer, settings_for(TrainerSettings, bus_config, out_dir=tmp_path / "jobs"), "trainer")
    services(run_agent, settings_for(AgentSettings, bus_config), "agent")
    args = ["train-job", "--connect", endpoint, "--algo", "ppo", "--steps", "200"]
    assert main(args) == 0
    out, _ = _out_lines(capsys)
    path = out[1].split()[1]
    assert out[1].startswith(f"policy {path} sha256 ")
    assert out[2] == f"agent: switched to ppo:{Path(path).parent.name} from its next step"  # the job's name


def test_train_job_names_an_agent_rejection_and_a_silent_agent(bus_config, tmp_path, caplog):
    policy = str(tmp_path / "policy.zip")
    with Bus(bus_config, "agent") as agent, Bus(bus_config, "trainer") as session:
        statuses = session.fifo(POLICY_STATUS)
        assert agent_verdict(session, statuses, policy, 5.0)["alive"] is False
        agent.declare_alive()
        session.wait_alive(["agent"], 10)
        deadline = time.monotonic() + 10
        while "agent" not in session.alive():  # a loaded machine may answer the liveliness query late
            assert time.monotonic() < deadline, "the agent's token is not found by a liveliness query"
        assert verdict_line(agent_verdict(session, statuses, policy, 0.2), 0.2) == \
            "agent: no verdict within 0.2 s (--verdict-s)"
        publisher = agent.publisher(POLICY_STATUS)
        assert publisher.wait_for_subscribers(10)
        publisher.put(PolicyStatus(path="other.zip", accepted=True, active_policy="other.zip"))
        publisher.put(PolicyStatus(path=policy, accepted=False, active_policy="periodic", reason="no such file"))
        verdict = agent_verdict(session, statuses, policy, 10.0)
    assert verdict == {"alive": True, "accepted": False, "active_policy": "periodic", "reason": "no such file"}
    assert verdict_line(verdict, 10.0) == "agent: rejected it (no such file); keeps periodic"


def test_a_failing_training_job_ends_the_command_with_its_error(services, bus, bus_config, endpoint, tmp_path,
                                                                capsys):
    pytest.importorskip("shared.rl.training")
    settings = settings_for(TrainerSettings, bus_config, out_dir=tmp_path / "jobs", max_solve_failures=1)
    services(run_trainer, settings, "trainer")
    bus.wait_alive(["trainer"], 30)
    assert main(["train-job", "--connect", endpoint, "--steps", "200", "--remote-solver", "--wait-s", "2"]) == 3
    _one_error_line(capsys.readouterr().err, "the trainer is alive, but these services it needs are not alive "
                                             "after 2 s: solver")
    with Bus(bus_config, "solver") as silent:  # a solver's token, and nothing that answers: the first solve fails
        silent.declare_alive()
        assert main(["train-job", "--connect", endpoint, "--steps", "200", "--remote-solver"]) == 2
    out, err = _out_lines(capsys)
    job_id = out[0].split()[1].rstrip(":")
    _one_error_line(err, f"train-job: job {job_id} ended at step 0 of 200: SolverLostError: ", "no policy")


def test_a_commands_session_reports_what_it_rejects_on_its_own_error_key(bus, endpoint):
    args = argparse.Namespace(command="train-job", arm_id=bus.arm_id, zenoh_config=None, connect=[endpoint], mode=None)
    errors = bus.fifo(ERRORS[CLI])
    with open_session(args, 10) as session:
        progress = session.fifo(PROGRESS)
        garbage = bus.raw_publisher(bus.key(PROGRESS))
        assert garbage.wait_for_subscribers(5)
        garbage.put(b'{"steps_done": "many"}', encoding_of(TrainProgress))
        deadline = time.monotonic() + 10
        while progress.invalid == 0 and time.monotonic() < deadline:  # decoded (and refused) by recv
            assert progress.recv(0.1) is None
        assert progress.invalid == 1
    report = errors.recv(5)
    assert report is not None and (report.service, report.key) == (CLI, bus.key(PROGRESS))
    assert report.kind == "invalid_message"
    assert CLI not in SERVICES  # a command's session declares no liveliness token


def test_version_is_the_package_version(capsys):
    assert main(["--version"]) == 0
    version = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["project"]["version"]
    assert capsys.readouterr().out == f"etdeepc {version}\n" == f"etdeepc {importlib.metadata.version('etdeepc')}\n"
