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
from tests.integration.conftest import start_loop_services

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
