"""The agent over the bus: no solver, a late solver, bad requests, bad policy files."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from services.agent.service import AgentSettings
from services.agent.service import run as run_agent
from services.mocap.service import MocapSettings
from services.mocap.service import run as run_mocap
from services.plant.service import PlantSettings
from services.plant.service import run as run_plant
from shared.bus import Bus
from shared.codec import RemoteError
from shared.errors import InputError
from shared.messages import ArmCommand, EpisodeRequest, ErrorReply, PolicyAnnouncement, TipPose
from shared.remote_solve import answer
from shared.topics import COMMAND, DECISION, ERRORS, POLICY, POLICY_STATUS, RESET, RUN, SOLVE, STATE, TIP
from tests.integration.conftest import settings_for, start_loop_services


@pytest.fixture
def loop_without_solver(services, bus: Bus, bus_config):
    services(run_plant, settings_for(PlantSettings, bus_config), "plant")
    services(run_mocap, settings_for(MocapSettings, bus_config), "mocap")
    services(run_agent, settings_for(AgentSettings, bus_config, solve_deadline_s=0.3), "agent")
    bus.wait_alive(["plant", "mocap", "agent"], 30)
    return bus.client(RUN, 60)


def test_without_a_solver_the_agent_holds_and_says_why(loop_without_solver, bus: Bus, caplog):
    decisions = bus.fifo(DECISION)
    with caplog.at_level(logging.WARNING, logger="shared.agent_episode"):
        summary = loop_without_solver.call(EpisodeRequest(steps=6))
    failures = [r.getMessage() for r in caplog.records if "failed" in r.getMessage()]
    assert len(failures) == 1 and "the solve of step 0 failed (" in failures[0], failures  # the rest are counted
    assert (summary.steps, summary.solve_failures, summary.trigger_rate) == (6, 6, 1.0)
    got = [decisions.recv(5) for _ in range(6)]
    assert all(d.solve and d.solve_error and "no queryable" in d.solve_error for d in got)
    assert all(d.motor_steps == (0.0, 0.0, 0.0) for d in got)  # nothing planned: the start command is held
    assert [d.reason for d in got] == ["empty"] * 6


def episode_with_solver(services, bus: Bus, bus_config, controller, serve, steps: int, **agent_fields):
    """Plant, mocap and agent as services, and a solver on the router that answers through
    ``serve(count, request, reply)``; returns the summary of a ``steps``-step episode and its decisions."""
    services(run_plant, settings_for(PlantSettings, bus_config), "plant")
    services(run_mocap, settings_for(MocapSettings, bus_config), "mocap")
    services(run_agent, settings_for(AgentSettings, bus_config, **agent_fields), "agent")
    server = bus.serve(SOLVE)
    stop = threading.Event()

    def solver() -> None:
        count = 0
        while not stop.is_set():
            if (request := server.next(0.1)) is None:
                continue
            count += 1
            serve(count, request, answer(controller.solver, request.message, "test-solver"))

    worker = threading.Thread(target=solver, daemon=True)
    worker.start()
    bus.wait_alive(["plant", "mocap", "agent"], 30)
    decisions = bus.fifo(DECISION)
    try:
        summary = bus.client(RUN, 60).call(EpisodeRequest(steps=steps))
    finally:
        stop.set()
        worker.join(5)
    return summary, [decisions.recv(5) for _ in range(steps)]


def test_a_late_solve_keeps_the_buffer(services, bus: Bus, bus_config, controller):
    late: list[threading.Timer] = []
    deadlines = []

    def serve(count, request, reply) -> None:  # the third request is answered too late
        deadlines.append(request.message.deadline_s)  # the agent says how long it waits
        if count == 3:
            late.append(threading.Timer(1.2, request.reply, (reply,)))
            late[-1].start()
        else:
            request.reply(reply)

    try:
        summary, got = episode_with_solver(services, bus, bus_config, controller, serve, 5, solve_deadline_s=0.5)
    finally:
        for timer in late:
            timer.join(5)  # the late answer goes out while the session is still open
    assert [d.solve_error is None for d in got] == [True, True, False, True, True]
    assert "no reply within 0.5 s" in got[2].solve_error
    assert got[2].buffer_left == got[1].buffer_left - 1  # the buffered input was used
    assert got[3].reason == "failed"  # the supervisor forces the next solve
    assert summary.solve_failures == 1 and deadlines == [0.5] * 5


def test_on_a_wall_clock_a_silent_solver_does_not_slow_the_clock(services, bus: Bus, bus_config):
    """A replica that takes every request and answers none: each step waits the default deadline,
    which fits the period, holds the last command and stays on the 10 Hz clock (with the former
    1 s deadline, 10 steps took 10 s)."""
    services(run_plant, settings_for(PlantSettings, bus_config, clock="wallclock", rate_hz=10.0), "plant")
    services(run_mocap, settings_for(MocapSettings, bus_config), "mocap")
    services(run_agent, settings_for(AgentSettings, bus_config, clock="wallclock", rate_hz=10.0), "agent")
    silent = bus.serve(SOLVE)  # declared, never read
    bus.wait_alive(["plant", "mocap", "agent"], 30)
    decisions = bus.fifo(DECISION)
    summary = bus.client(RUN, 60).call(EpisodeRequest(steps=10))
    got = [decisions.recv(5) for _ in range(10)]
    assert (summary.steps, summary.solve_failures) == (10, 10)
    assert all("no reply within 0.025 s" in d.solve_error for d in got)
    assert summary.wall_time_s < 3.0  # 1 s on the clock; more only on a loaded machine
    assert silent.channel.received >= 10  # every step's request reached the replica: the failures are timeouts


def test_an_agent_whose_deadline_outlasts_its_period_says_so_at_start(services, bus: Bus, bus_config, caplog):
    with caplog.at_level(logging.WARNING, logger="services.agent.service"):
        services(run_agent, settings_for(AgentSettings, bus_config, clock="wallclock", solve_deadline_s=0.2), "agent")
        bus.wait_alive(["agent"], 30)
    assert "solve_deadline_s 0.2 s is not shorter than the 0.15 s a step of the 4 Hz clock leaves" in caplog.text


def test_a_plan_beyond_the_actuator_range_keeps_the_buffer(services, bus: Bus, bus_config, controller):
    def serve(count, request, reply) -> None:  # the second plan is well formed but out of the actuator's reach
        if count == 2:
            reply = reply.model_copy(update={"u_steps": [(1e6, 0.0, 0.0)] * len(reply.u_steps)})
        request.reply(reply)

    # before: the plant refused u_t, no pose came and the episode failed
    summary, got = episode_with_solver(services, bus, bus_config, controller, serve, 4, pose_timeout_s=2.0)
    assert "outside the actuator range" in got[1].solve_error and got[1].buffer_left == got[0].buffer_left - 1
    assert all(max(map(abs, d.motor_steps)) <= 3200 for d in got)
    assert summary.steps == 4 and summary.solve_failures == 1


def test_bad_episode_request_and_bad_commands_leave_services_running(services, bus: Bus, bus_config, dataset_file):
    start_loop_services(services, bus_config, dataset_file)
    bus.wait_alive(["plant", "mocap", "solver", "agent"], 30)
    run = bus.client(RUN, 60)
    with pytest.raises(RemoteError) as info:
        run.call(EpisodeRequest(policy="sometimes"))
    assert info.value.reply.kind == "input" and info.value.reply.field == "policy"
    with pytest.raises(RemoteError) as info:
        run.call(EpisodeRequest(reference="square"))
    assert info.value.reply.field == "reference"
    with pytest.raises(RemoteError) as info:
        run.call(EpisodeRequest(reference="file:does-not-exist.csv"))
    assert info.value.reply.field == "reference" and "does-not-exist.csv" in info.value.reply.message
    with pytest.raises(RemoteError) as info:  # a good policy in a bad request is not taken up
        run.call(EpisodeRequest(policy="threshold:5", reference="square"))
    assert info.value.reply.field == "reference"
    for key, body, field in ((bus.key(RUN), b'{"steps": 1000000000}', "steps"),  # its reference alone: 10^9 rows
                             (bus.key(RUN), b'{"steps": 3, "rho": 1e308}', "rho"),  # the return would overflow
                             (bus.key(RUN), b'{"steps": 3, "seed": -1}', "seed"),
                             (bus.key(RESET), b'{"seed": -1}', "seed")):
        replies = list(bus.session.get(key, payload=body, timeout=10))
        assert len(replies) == 1 and replies[0].err is not None
        error = ErrorReply.model_validate_json(replies[0].err.payload.to_bytes())
        assert (error.kind, error.field) == ("invalid_request", field), error

    plant_errors, states = bus.fifo(ERRORS["plant"]), bus.fifo(STATE)
    with Bus(bus_config, "replay") as other:
        typed, raw = other.publisher(COMMAND, express=False), other.raw_publisher(bus.key(COMMAND))  # in order
        assert typed.wait_for_subscribers(5) and raw.wait_for_subscribers(5)
        typed.put(ArmCommand(step=0, motor_steps=(9000.0, 0.0, 0.0)))  # beyond the actuator
        raw.put(b'{"step": "zero"}', "application/json;ArmCommand")
        report = plant_errors.recv(5)
        assert report.kind == "invalid_command" and "motor_steps" in report.message
        assert plant_errors.recv(5).kind == "invalid_message"
    assert states.recv(0.3) is None  # neither produced a measurement
    summary = run.call(EpisodeRequest(steps=3))  # everything still serves
    assert summary.steps == 3 and summary.policy == "periodic"
    with Bus(bus_config, "replay") as other:  # a command of another episode, e.g. from a recording
        stale = other.publisher(COMMAND)
        assert stale.wait_for_subscribers(5)
        last = None
        while last is None or (last.episode, last.step) != (summary.episode, summary.steps - 1):
            last = states.recv(10)  # the episode's own states, to its last
            assert last is not None, "the episode's last state never came"
        stale.put(ArmCommand(episode=summary.episode - 1, step=3, motor_steps=(300.0, 0.0, 0.0)))
        assert states.recv(0.5) is None  # the plant stays where the episode left it


def test_a_bad_reference_setting_stops_the_agent_at_start(bus: Bus, bus_config):
    from services.agent.service import Agent

    with pytest.raises(InputError, match="reference"):
        Agent(settings_for(AgentSettings, bus_config, reference="zigzag"), bus)


def test_a_failed_start_up_episode_leaves_the_agent_serving(services, bus: Bus, bus_config):
    agent = services(run_agent, settings_for(AgentSettings, bus_config, autostart=1, require=[], pose_timeout_s=0.3),
                     "agent")
    run = bus.client(RUN, 10)
    assert run.wait_for_server(10)
    with pytest.raises(RemoteError) as info:  # still no plant: the request fails, it is not lost
        run.call(EpisodeRequest(steps=2))
    assert info.value.reply.kind == "plant"
    assert agent.thread.is_alive()


def test_a_one_shot_agent_whose_episode_fails_says_so(services, bus_config):
    agent = services(run_agent, settings_for(AgentSettings, bus_config, autostart=1, exit_when_done=True, require=[],
                                             pose_timeout_s=0.3), "agent")
    agent.thread.join(30)
    with pytest.raises(TimeoutError, match="plant/reset"):  # the exit status of `python -m services.agent`: 3
        agent.stop()
    agent.result.clear()  # seen: the fixture need not raise it again


def test_bad_policy_files_are_rejected_and_the_old_policy_stays(loop_without_solver, bus: Bus, tmp_path):
    statuses = bus.fifo(POLICY_STATUS)
    announce = bus.publisher(POLICY)
    assert announce.wait_for_subscribers(5)
    broken = tmp_path / "broken.zip"
    broken.write_bytes(b"not a zip archive")
    from shared.policy_swap import sha256_of

    for path, sha in ((tmp_path / "missing.zip", "0" * 64), (broken, "1" * 64), (broken, sha256_of(broken))):
        announce.put(PolicyAnnouncement(job_id="j", path=str(path), sha256=sha, algorithm="ppo", rho=0.5, seed=0,
                                        steps=10))
    verdicts = [statuses.recv(10) for _ in range(3)]
    assert [v.accepted for v in verdicts] == [False, False, False]
    assert "no such file" in verdicts[0].reason and "SHA-256" in verdicts[1].reason
    assert "broken.zip" in verdicts[2].reason
    assert {v.active_policy for v in verdicts} == {"periodic"}
    assert loop_without_solver.call(EpisodeRequest(steps=2)).policy == "periodic"


def test_stale_or_foreign_poses_do_not_confuse_lockstep(services, bus: Bus, bus_config, dataset_file):
    start_loop_services(services, bus_config, dataset_file, solve_deadline_s=10.0)  # the flood may slow a solve
    bus.wait_alive(["plant", "mocap", "solver", "agent"], 30)
    run = bus.client(RUN, 60)
    clean = run.call(EpisodeRequest(steps=20, seed=1))
    stop = threading.Event()
    with Bus(bus_config, "replay") as other:
        tips = other.publisher(TIP)
        assert tips.wait_for_subscribers(5)

        def foreign() -> None:  # poses of another episode, for every step, all through the episode
            while not stop.is_set():
                for step in range(-1, 20):
                    tips.put(TipPose(episode=clean.episode + 100, step=step, x_mm=50.0, y_mm=50.0, z_mm=-50.0))
                time.sleep(0.005)

        flood = threading.Thread(target=foreign, daemon=True)
        flood.start()
        try:
            noisy = run.call(EpisodeRequest(steps=20, seed=1))
        finally:
            stop.set()
            flood.join(5)
    assert noisy.steps == 20 and noisy.solve_failures == 0
    assert (noisy.rmse_full_mm, noisy.return_) == (clean.rmse_full_mm, clean.return_)  # lockstep: the same run


def test_a_foreign_pose_just_after_a_lockstep_pose_does_not_hide_it(bus: Bus, bus_config):
    """A replay running during an episode: its pose may arrive before the agent has read the live one."""
    from services.agent.service import Agent
    from shared.codec import encode, encoding_of

    agent = Agent(settings_for(AgentSettings, bus_config), bus)
    tips = agent.ports.plant.wait_pose.__self__  # the agent's subscription to the poses
    live = TipPose(episode=7, step=3, x_mm=1.0, y_mm=2.0, z_mm=-90.0)
    for pose in (live, TipPose(episode=1, step=30, x_mm=50.0, y_mm=50.0, z_mm=-50.0)):
        tips.channel.put((bus.key(TIP), encode(pose), encoding_of(TipPose), 0))
    assert agent.ports.plant.wait_pose(lambda p: p.episode == 7 and p.step == 3, 0.5) == live


def test_a_stop_request_ends_a_running_episode_at_the_next_step(services, bus: Bus, bus_config):
    services(run_plant, settings_for(PlantSettings, bus_config), "plant")
    services(run_mocap, settings_for(MocapSettings, bus_config), "mocap")
    agent = services(run_agent, settings_for(AgentSettings, bus_config, solve_deadline_s=0.2), "agent")
    bus.wait_alive(["plant", "mocap", "agent"], 30)
    decisions = bus.fifo(DECISION)
    outcome: dict[str, Exception] = {}

    def run() -> None:
        try:
            bus.client(RUN, 60).call(EpisodeRequest(steps=1000))  # without a solver: 0.2 s per step
        except RemoteError as exc:
            outcome["error"] = exc

    caller = threading.Thread(target=run)
    caller.start()
    assert decisions.recv(10) is not None  # the episode runs
    start = time.monotonic()
    assert agent.stop(5) == 0
    assert time.monotonic() - start < 4.0  # not the 200 s the episode had left
    caller.join(5)
    assert outcome["error"].reply.kind == "cancelled" and "the agent is stopping" in outcome["error"].reply.message


def test_an_accepted_policy_is_named_as_the_one_in_use_and_runs_the_next_episode(loop_without_solver, bus: Bus,
                                                                                    caplog):
    from pathlib import Path

    from shared.policy_swap import sha256_of

    committed = Path(__file__).parents[2] / "models" / "ppo_rho1_seed0" / "policy.zip"
    statuses = bus.fifo(POLICY_STATUS)
    announce = bus.publisher(POLICY)
    assert announce.wait_for_subscribers(5)
    announce.put(PolicyAnnouncement(job_id="j", path=str(committed), sha256=sha256_of(committed), algorithm="ppo",
                                    rho=1.0, seed=0, steps=50_000))
    verdict = statuses.recv(30)
    assert verdict.accepted and verdict.reason is None
    assert verdict.active_policy == "ppo:ppo_rho1_seed0"  # in use from the next step on
    with caplog.at_level(logging.INFO, logger="services.agent.service"):
        assert loop_without_solver.call(EpisodeRequest(steps=2)).policy == "ppo:ppo_rho1_seed0"
    assert any(": ppo:ppo_rho1_seed0 on circle, 2 steps" in r.getMessage() for r in caplog.records)  # its log line


def test_a_malformed_solver_reply_keeps_the_buffer(services, bus: Bus, bus_config, controller):
    """A reply that is no SolveReply is a failed solve like any other, not the end of the episode."""
    from shared.bus_query import zenoh_encoding
    from shared.messages import SolveReply

    def serve(count, request, reply) -> None:  # the second reply is not a valid SolveReply
        if count == 2:
            with request._query as query:  # below the typed reply, on purpose
                query.reply(request.key, b'{"request_id": "two"}', encoding=zenoh_encoding(SolveReply))
        else:
            request.reply(reply)

    summary, got = episode_with_solver(services, bus, bus_config, controller, serve, 4)
    assert "invalid SolveReply payload" in got[1].solve_error and got[1].buffer_left == got[0].buffer_left - 1
    assert got[2].reason == "failed" and got[2].solve_error is None
    assert summary.steps == 4 and summary.solve_failures == 1


def test_the_plant_serves_the_twin_with_its_configured_effects(services, bus: Bus, bus_config):
    import numpy as np

    from shared.arm.effects import NonIdealEffects
    from shared.arm.params import ArmParams
    from shared.arm.twin import SimArm
    from shared.messages import ResetRequest

    effects = NonIdealEffects(payload_offset_mm=(1.5, -0.5, 0.0), backlash_steps=12.0)
    services(run_plant, settings_for(PlantSettings, bus_config, effects=effects), "plant")
    bus.wait_alive(["plant"], 30)
    states, commands = bus.fifo(STATE), bus.publisher(COMMAND)
    assert commands.wait_for_subscribers(5)
    bus.client(RESET, 10).call(ResetRequest(episode=1, seed=4))
    assert states.recv(5).step == -1
    commands.put(ArmCommand(episode=1, step=0, motor_steps=(300.0, 0.0, 0.0)))
    state = states.recv(5)
    twin, nominal = SimArm(ArmParams(), effects, seed=4), SimArm(ArmParams(), seed=4)
    twin.reset(4), nominal.reset(4)
    expected = twin.step(np.array([300.0, 0.0, 0.0])).tip_mm
    assert (state.step, state.motor_steps) == (0, (300.0, 0.0, 0.0))
    np.testing.assert_array_equal(state.sim_tip_mm, expected)
    assert not np.allclose(expected, nominal.step(np.array([300.0, 0.0, 0.0])).tip_mm, atol=0.5)


def test_a_gap_in_frames_is_a_warning_behind_a_wall_clock_plant_only(services, bus: Bus, bus_config, caplog):
    """A lockstep plant sends states only for commands, so after every episode the frames stop."""
    import logging

    from shared.messages import ArmState

    services(run_mocap, settings_for(MocapSettings, bus_config, stale_after_s=0.3), "mocap")
    bus.wait_alive(["mocap"], 30)
    states, poses = bus.publisher(STATE), bus.fifo(TIP)
    assert states.wait_for_subscribers(5)
    for step, clock in enumerate(("lockstep", "wallclock")):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="services.mocap.service"):
            states.put(ArmState(step=step, motor_steps=(0.0, 0.0, 0.0), sim_tip_mm=(0.0, 0.0, -93.0), clock=clock))
            assert poses.recv(5) is not None
            deadline = time.monotonic() + 5
            while not [r for r in caplog.records if "no frame for" in r.getMessage()] and time.monotonic() < deadline:
                time.sleep(0.05)
        gap = [r for r in caplog.records if "no frame for" in r.getMessage()]
        assert [r.levelname for r in gap] == (["INFO"] if clock == "lockstep" else ["WARNING"]), clock


@pytest.mark.parametrize("reset_timeout_s", [5.0, 0.4])
def test_a_plant_may_take_its_reset_timeout_to_home_the_arm(services, bus: Bus, bus_config, reset_timeout_s):
    """The real arm homes before it answers a reset: longer than the pose timeout, shorter than the reset's."""
    from services.shell import serve_in_thread
    from shared.messages import ArmState, ResetRequest

    stop = threading.Event()
    with Bus(bus_config, "plant") as plant:
        poses, commands = plant.publisher(TIP), plant.fifo(COMMAND)

        def homing_reset(request) -> None:
            time.sleep(0.8)  # the homing move
            message: ResetRequest = request.message
            request.reply(ArmState(episode=message.episode, step=-1, motor_steps=(0.0, 0.0, 0.0)))
            poses.put(TipPose(episode=message.episode, step=-1, x_mm=0.0, y_mm=0.0, z_mm=-93.0))

        def answer_commands() -> None:
            while not stop.is_set():
                if (command := commands.recv(0.1)) is not None:
                    poses.put(TipPose(episode=command.episode, step=command.step, x_mm=0.0, y_mm=0.0, z_mm=-93.0))

        resets = serve_in_thread(plant.serve(RESET), homing_reset, stop)
        answering = threading.Thread(target=answer_commands)
        answering.start()
        try:
            services(run_agent, settings_for(AgentSettings, bus_config, solve_deadline_s=0.2, pose_timeout_s=0.3,
                                             reset_timeout_s=reset_timeout_s), "agent")
            bus.wait_alive(["agent"], 30)
            run = bus.client(RUN, 30)
            if reset_timeout_s > 0.8:
                assert run.call(EpisodeRequest(steps=2)).steps == 2
            else:
                with pytest.raises(RemoteError, match="plant/reset: no reply within 0.4 s"):
                    run.call(EpisodeRequest(steps=2))
        finally:
            stop.set()
            resets.join()
            answering.join()
