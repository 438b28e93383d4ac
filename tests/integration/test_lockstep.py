"""The distributed lockstep run reproduces the in-process run exactly (same commands, same metrics)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.episode import run_episode
from shared.messages import EpisodeRequest
from shared.policy_spec import parse_policy
from shared.references import circle
from shared.topics import DECISION, RUN, TIP
from tests.integration.conftest import settings_for, start_loop_services

STEPS = 200


@pytest.mark.parametrize(("spec", "seed"), [("periodic", 0), ("threshold:0.235", 3)])
def test_distributed_episode_equals_in_process(services, bus, bus_config, dataset_file, controller, spec, seed):
    start_loop_services(services, bus_config, dataset_file)
    decisions, poses = bus.fifo(DECISION), bus.fifo(TIP)
    bus.wait_alive(["plant", "mocap", "solver", "agent"], 60)
    summary = bus.client(RUN, 120).call(EpisodeRequest(policy=spec, steps=STEPS, seed=seed))

    local = run_episode(SimArm(ArmParams(), seed=seed), controller.loop(), parse_policy(spec),
                        circle(ArmParams(), STEPS), rho=0.5, seed=seed)
    expected = local.metrics()
    for key in ("rmse_mm", "rmse_full_mm", "trigger_rate", "return"):
        assert getattr(summary, "return_" if key == "return" else key) == pytest.approx(expected[key], abs=1e-9)
    assert (summary.steps, summary.solves, summary.solve_failures) == (STEPS, expected["solves"], 0)

    sent = [decisions.recv(5) for _ in range(STEPS)]
    measured = [poses.recv(5) for _ in range(STEPS + 1)][1:]  # the first pose is the start pose
    assert np.array_equal([d.motor_steps for d in sent], np.array(local.commands))
    assert [d.solve for d in sent] == local.solved
    assert np.array_equal([(p.x_mm, p.y_mm, p.z_mm) for p in measured], np.array(local.y_mm))


def test_wall_clock_episode_runs_on_the_clock(services, bus, bus_config, dataset_file, controller):
    from services.agent.service import AgentSettings
    from services.agent.service import run as run_agent
    from services.mocap.service import MocapSettings
    from services.mocap.service import run as run_mocap
    from services.plant.service import PlantSettings
    from services.plant.service import run as run_plant
    from services.solver.service import SolverSettings
    from services.solver.service import run as run_solver

    # The plant's clock (2 Hz) is slower than the agent's (10 Hz) and out of phase with it: each
    # command is still answered on arrival, so every pose read 50 ms later answers its own command.
    services(run_plant, settings_for(PlantSettings, bus_config, clock="wallclock", rate_hz=2.0), "plant")
    services(run_mocap, settings_for(MocapSettings, bus_config), "mocap")
    services(run_solver, settings_for(SolverSettings, bus_config, dataset=dataset_file), "solver")
    # A deadline longer than the default 25 ms, so that a loaded machine does not fail a solve.
    services(run_agent, settings_for(AgentSettings, bus_config, clock="wallclock", rate_hz=10.0,
                                     solve_deadline_s=0.5), "agent")
    bus.wait_alive(["plant", "mocap", "solver", "agent"], 60)
    tips = bus.fifo(TIP)
    summary = bus.client(RUN, 60).call(EpisodeRequest(steps=20, seed=1))
    assert (summary.steps, summary.solve_failures, summary.clock) == (20, 0, "wallclock")
    assert 0.9 * 20 / 10.0 < summary.wall_time_s < 3 * 20 / 10.0  # on the 10 Hz clock (slower on a loaded machine)
    local = run_episode(SimArm(ArmParams(), seed=1), controller.loop(), parse_policy("periodic"),
                        circle(ArmParams(), 20), rho=0.5, seed=1).metrics()
    # As in lockstep when every pose is read after its answer came; a pose late by 50 ms on a
    # loaded machine shifts y_ini by one sample, which costs millimetres (a plant sampling on its
    # own clock did that at most steps).
    assert summary.rmse_full_mm < local["rmse_full_mm"] + 0.5
    frames = [tips.recv(5)]
    while frames[-1] is not None and frames[-1].step < 19:
        frames.append(tips.recv(5))
    steps = [f.step for f in frames if f is not None]
    assert sorted(set(steps)) == list(range(-1, 20)) and steps == sorted(steps)  # each command answered, in order
    held = tips.recv(2.0)  # no more commands: the plant keeps sampling the held command
    assert held is not None and held.step == 19 and abs(held.x_mm - frames[-1].x_mm) < 0.2


def test_the_requested_rho_prices_the_episodes_solves(services, bus, bus_config, dataset_file, controller):
    """Solves forced by the supervisor are paid for too, and the decisions tell them from proposed ones."""
    start_loop_services(services, bus_config, dataset_file)
    decisions = bus.fifo(DECISION)
    bus.wait_alive(["plant", "mocap", "solver", "agent"], 60)
    run = bus.client(RUN, 60)
    summary = run.call(EpisodeRequest(policy="threshold:10", steps=60, seed=2, rho=2.0))
    local = run_episode(SimArm(ArmParams(), seed=2), controller.loop(), parse_policy("threshold:10"),
                        circle(ArmParams(), 60), rho=2.0, seed=2)
    metrics = local.metrics()
    assert summary.rho == 2.0 and summary.solves == metrics["solves"]
    assert summary.return_ == pytest.approx(metrics["return"], abs=1e-9)
    sent = [decisions.recv(5) for _ in range(60)]
    assert [(d.proposed, d.solve, d.reason) for d in sent] == list(zip(local.proposed, local.solved, local.reasons,
                                                                       strict=True))
    assert any(d.solve and not d.proposed for d in sent)  # the supervisor's horizon override
    default = run.call(EpisodeRequest(steps=30, seed=2))  # unset: the agent's own rho, 0.5
    assert default.rho == 0.5 and default.policy == "threshold:10"
