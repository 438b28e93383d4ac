"""The transport-free halves of the distributed loop: remote solve, plant links, policy swap, channels."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from shared.channels import FifoChannel, LatestChannel
from shared.codec import RemoteError
from shared.errors import InputError, SolverError
from shared.messages import ArmCommand, ArmState, ErrorReply, ResetRequest, SolveRequest, TipPose
from shared.policy_swap import SwitchablePolicy, sha256_of
from shared.references import circle, preview
from shared.remote_plant import EpisodeCancelledError, LockstepLink, PlantPorts, PlantTimeoutError, WallClockLink
from shared.remote_solve import RemoteSolve, answer
from shared.trigger.policies import PeriodicPolicy, ThresholdPolicy


def test_remote_solve_returns_the_in_process_plan(controller, params):
    u_ini, y_ini, ref = np.zeros((20, 3)), np.tile([0.0, 0.0, -93.0], (20, 1)), preview(circle(params), 3, 25)
    remote = RemoteSolve(lambda request: answer(controller.solver, request, "here"), 25)
    plan = remote(u_ini, y_ini, ref)
    local = controller.solver.solve(u_ini, y_ini, ref)
    assert np.array_equal(plan.u_steps, local.u_steps) and np.array_equal(plan.y_mm, local.y_mm)
    assert remote.last_reply.solver_id == "here" and remote.requests == 1
    sent = []
    RemoteSolve(lambda request: sent.append(request) or answer(controller.solver, request, "here"), 25,
                deadline_s=0.3)(u_ini, y_ini, ref)
    assert sent[0].deadline_s == 0.3  # so that a replica drops it once the caller has given up


def test_remote_failures_reach_the_loop_as_the_two_errors_it_handles(controller, params):
    args = np.zeros((20, 3)), np.tile([0.0, 0.0, -93.0], (20, 1)), preview(circle(params), 3, 25)

    def error_reply(_request: SolveRequest):
        raise RemoteError("k", ErrorReply(kind="solver", message="infeasible"))

    with pytest.raises(SolverError, match="infeasible"):
        RemoteSolve(error_reply, 25)(*args)
    with pytest.raises(SolverError, match="expected 30"):
        RemoteSolve(lambda r: answer(controller.solver, r, "x"), 30)(*args)

    def wrong_id(request: SolveRequest):
        return answer(controller.solver, request.model_copy(update={"request_id": 99}), "x")

    with pytest.raises(SolverError, match="request 99"):
        RemoteSolve(wrong_id, 25)(*args)

    def silent(_request: SolveRequest):
        raise TimeoutError("no reply")

    with pytest.raises(TimeoutError):
        RemoteSolve(silent, 25)(*args)


def test_a_plan_beyond_the_actuator_range_is_a_solver_error(controller, params):
    args = np.zeros((20, 3)), np.tile([0.0, 0.0, -93.0], (20, 1)), preview(circle(params), 3, 25)

    def rogue(request: SolveRequest):  # the right shape, but inputs no plant accepts
        reply = answer(controller.solver, request, "rogue")
        return reply.model_copy(update={"u_steps": [(3200.6, 0.0, 0.0)] * 25})

    remote = RemoteSolve(rogue, 25, params.actuator.max_abs_steps)
    with pytest.raises(SolverError, match="malformed plan from rogue.*3201 steps, outside the actuator range"):
        remote(*args)
    inside = RemoteSolve(lambda r: answer(controller.solver, r, "x"), 25, params.actuator.max_abs_steps)
    assert inside(*args).u_steps.shape == (25, 3)


def test_a_plan_with_too_few_predicted_outputs_names_them(controller, params):
    args = np.zeros((20, 3)), np.tile([0.0, 0.0, -93.0], (20, 1)), preview(circle(params), 3, 25)

    def short(request: SolveRequest):  # every input, one predicted output missing
        reply = answer(controller.solver, request, "short")
        return reply.model_copy(update={"y_mm": reply.y_mm[:-1]})

    with pytest.raises(SolverError, match=r"malformed plan from short: y_mm: plan of 24 rows, expected 25"):
        RemoteSolve(short, 25)(*args)


class Wire:
    """An in-memory plant+mocap: the plant answers each command with a pose (a transport, not a mock of one)."""

    def __init__(self, answer_steps: set[int] | None = None) -> None:
        self.sent: list[ArmCommand] = []
        self.poses = FifoChannel()
        self.answer_steps = answer_steps
        self.episode = None
        self.resets: list[ResetRequest] = []

    def reset(self, request: ResetRequest) -> ArmState:
        self.episode = request.episode
        self.resets.append(request)
        self.poses.put(TipPose(episode=request.episode, step=-1, x_mm=0.0, y_mm=0.0, z_mm=-93.0))
        return ArmState(episode=request.episode, step=-1, motor_steps=(0.0, 0.0, 0.0))

    def send(self, command: ArmCommand) -> None:
        self.sent.append(command)
        if self.answer_steps is None or command.step in self.answer_steps:
            self.poses.put(TipPose(episode=command.episode, step=command.step, x_mm=float(command.step), y_mm=0.0,
                                   z_mm=-90.0))

    def wait_pose(self, accept, timeout_s):
        while (pose := self.poses.get(timeout_s)) is not None:
            if accept is None or accept(pose):
                return pose
        return None

    def ports(self) -> PlantPorts:
        return PlantPorts(self.reset, self.send, self.wait_pose)


def test_lockstep_link_pairs_each_command_with_its_pose():
    wire = Wire()
    link = LockstepLink(wire.ports(), episode=5, pose_timeout_s=0.1)
    assert np.array_equal(link.reset(3).tip_mm, [0.0, 0.0, -93.0])
    wire.poses.put(TipPose(episode=4, step=0, x_mm=99.0, y_mm=0.0, z_mm=0.0))  # another episode's: skipped
    assert link.step(np.array([1.0, 2.0, 3.0])).tip_mm[0] == 0.0
    assert link.step(np.array([1.0, 2.0, 3.0])).tip_mm[0] == 1.0
    assert [(c.episode, c.step, c.motor_steps) for c in wire.sent] == [(5, 0, (1.0, 2.0, 3.0)), (5, 1, (1.0, 2.0, 3.0))]


def test_a_stop_ends_the_wait_for_a_pose_that_does_not_come():
    stop = threading.Event()
    link = LockstepLink(Wire(answer_steps=set()).ports(), episode=5, pose_timeout_s=30.0, stop=stop)
    link.reset(0)
    threading.Timer(0.2, stop.set).start()
    start = time.monotonic()
    with pytest.raises(EpisodeCancelledError):
        link.step(np.zeros(3))  # the plant never answers; the agent is asked to stop meanwhile
    assert time.monotonic() - start < 5.0  # the stop, not the 30 s pose timeout, ended it


def test_each_decision_goes_out_right_after_its_command(controller):
    from shared.agent_episode import AgentPorts, EpisodePlan, run_remote_episode

    wire, events = Wire(), []

    def send(command: ArmCommand) -> None:
        events.append(("command", command.step, command.motor_steps))
        wire.send(command)

    ports = AgentPorts(plant=PlantPorts(wire.reset, send, wire.wait_pose),
                       solve=lambda request: answer(controller.solver, request, "here"),
                       publish_decision=lambda d: events.append(("decision", d.step, d.motor_steps)))
    summary, log = run_remote_episode(ports, PeriodicPolicy(), EpisodePlan(steps=6), episode=2)
    assert summary.steps == 6 and summary.solves == 6
    assert [kind for kind, *_ in events] == ["command", "decision"] * 6
    assert all(c[1:] == d[1:] for c, d in zip(events[::2], events[1::2], strict=True))  # same step, same u_t
    assert [step for _, step, _ in events[::2]] == list(range(6))


@pytest.mark.parametrize("clock", ["lockstep", "wallclock"])
def test_the_reset_tells_the_plant_the_length_of_the_reference_it_runs(controller, params, clock):
    from shared.agent_episode import AgentPorts, EpisodePlan, run_remote_episode

    wire = Wire()
    ports = AgentPorts(plant=wire.ports(), solve=lambda request: answer(controller.solver, request, "here"),
                       publish_decision=lambda _decision: None)
    plan = EpisodePlan(steps=6, clock=clock, rate_hz=100.0)  # a file's reference is as long as the file: 4 rows
    summary, _ = run_remote_episode(ports, PeriodicPolicy(), plan, episode=3, reference=circle(params, 4))
    assert summary.steps == 4 and [(r.episode, r.steps) for r in wire.resets] == [(3, 4)]


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_a_pose_that_overflows_the_metrics_ends_the_episode_with_a_typed_error(controller):
    from shared.agent_episode import AgentPorts, EpisodePlan, NonFiniteMetricsError, run_remote_episode

    wire = Wire()

    def far_off(command: ArmCommand) -> None:  # finite, but its squared error is not
        wire.poses.put(TipPose(episode=command.episode, step=command.step, x_mm=1e200, y_mm=0.0, z_mm=-90.0))

    ports = AgentPorts(plant=PlantPorts(wire.reset, far_off, wire.wait_pose),
                       solve=lambda request: answer(controller.solver, request, "here"),
                       publish_decision=lambda _decision: None)
    with pytest.raises(NonFiniteMetricsError, match="rmse_mm, rmse_full_mm, return not finite"):
        run_remote_episode(ports, PeriodicPolicy(), EpisodePlan(steps=3), episode=2)


def test_lockstep_link_gives_up_on_a_silent_plant():
    link = LockstepLink(Wire(answer_steps={0}).ports(), episode=1, pose_timeout_s=0.05)
    link.reset(0)
    link.step(np.zeros(3))
    with pytest.raises(PlantTimeoutError, match="step 1"):
        link.step(np.zeros(3))


def test_wall_clock_link_keeps_time_and_holds_the_last_pose():
    now = [0.0]
    sleeps: list[float] = []

    def sleep(seconds: float) -> None:
        sleeps.append(seconds)
        now[0] += seconds

    with pytest.raises(InputError, match="settle_s"):
        WallClockLink(Wire().ports(), episode=2, rate_hz=4.0, pose_timeout_s=0.1, settle_s=0.3)
    wire = Wire(answer_steps={0})
    link = WallClockLink(wire.ports(), episode=2, rate_hz=4.0, pose_timeout_s=0.6, clock=lambda: now[0], sleep=sleep)
    link.reset(0)
    first = link.step(np.zeros(3))
    held = link.step(np.zeros(3))
    assert sleeps == pytest.approx([0.1, 0.15, 0.1, 0.15])  # settle, then the rest of the 4 Hz period
    assert first.fresh and not held.fresh and np.array_equal(first.tip_mm, held.tip_mm)
    link.step(np.zeros(3))  # 0.5 s since the last pose: still held
    with pytest.raises(PlantTimeoutError, match="in the last 0.6 s"):  # 0.75 s: the plant is taken for dead
        link.step(np.zeros(3))


def test_wall_clock_link_counts_late_steps_and_held_poses():
    now = [0.0]

    def sleep(seconds: float) -> None:
        now[0] += seconds

    link = WallClockLink(Wire(answer_steps={0, 2}).ports(), episode=2, rate_hz=4.0, pose_timeout_s=5.0,
                         clock=lambda: now[0], sleep=sleep)
    link.reset(0)
    link.step(np.zeros(3))  # on time, fresh
    now[0] += 0.3  # the agent's step (a slow solve) outlasts the 0.25 s period
    link.step(np.zeros(3))  # late, and no pose: held
    start = now[0]
    link.step(np.zeros(3))  # on time again, fresh: the tick was taken from the late end
    assert (link.late_steps, link.held_poses) == (1, 1) and now[0] - start == pytest.approx(0.25)


@pytest.mark.parametrize("clock", ["lockstep", "wallclock"])
def test_a_stop_request_cancels_the_episode_at_the_next_step(controller, clock):
    from shared.agent_episode import AgentPorts, EpisodePlan, run_remote_episode

    wire, stop = Wire(), threading.Event()

    def send(command: ArmCommand) -> None:
        if command.step == 2:
            stop.set()
        wire.send(command)

    ports = AgentPorts(plant=PlantPorts(wire.reset, send, wire.wait_pose),
                       solve=lambda request: answer(controller.solver, request, "here"),
                       publish_decision=lambda _decision: None)
    plan = EpisodePlan(steps=50, clock=clock, rate_hz=100.0, settle_s=0.0)
    with pytest.raises(EpisodeCancelledError, match="before step 3"):
        run_remote_episode(ports, PeriodicPolicy(), plan, episode=2, stop=stop)
    assert [c.step for c in wire.sent] == [0, 1, 2]


def test_switchable_policy_validates_before_it_swaps(tmp_path):
    good, bad = tmp_path / "good.zip", tmp_path / "bad.zip"
    good.write_bytes(b"weights")
    bad.write_bytes(b"garbage")

    def load(path: str):
        if path.endswith("bad.zip"):
            raise ValueError("not a policy")
        return ThresholdPolicy(1e9)

    policy = SwitchablePolicy(PeriodicPolicy(), load)
    assert not policy.offer(str(tmp_path / "none.zip")).accepted
    too_long = policy.offer("p" * 5000 + ".zip")  # a name the OS refuses to look up: a rejection, not a raise
    assert not too_long.accepted and "File name too long" in too_long.reason
    assert not policy.offer(str(tmp_path / "a\x00b.zip")).accepted
    assert "SHA-256" in policy.offer(str(good), "0" * 64).reason
    assert "not a policy" in policy.offer(str(bad)).reason
    assert policy.name == "periodic" and policy.propose(np.zeros(6)) is True
    assert policy.offer(str(good), sha256_of(good)).accepted
    assert policy.name == "periodic" and policy.next_name == "threshold:1e+09"  # the swap waits for the next step
    assert policy.propose(np.ones(6)) is False and policy.name == "threshold:1e+09"


def test_a_swapped_in_policy_starts_from_the_episode_seed(tmp_path):
    class Seeded:
        name = "seeded"

        def __init__(self) -> None:
            self.seeds: list[int | None] = []

        def reset(self, seed: int | None) -> None:
            self.seeds.append(seed)

        def propose(self, observation: np.ndarray) -> bool:
            return True

    new, file = Seeded(), tmp_path / "new.zip"
    file.write_bytes(b"weights")
    policy = SwitchablePolicy(PeriodicPolicy(), lambda path: new)
    policy.reset(7)
    policy.propose(np.zeros(6))
    assert policy.offer(str(file)).accepted and new.seeds == []
    policy.propose(np.zeros(6))
    assert policy.name == "seeded" and new.seeds == [7]


def test_latest_channel_keeps_only_the_newest():
    channel: LatestChannel[int] = LatestChannel()
    for value in range(5):
        channel.put(value)
    assert channel.get(0.1) == 4 and channel.get(0.01) is None
    assert (channel.received, channel.overwritten) == (5, 4)
    threading.Timer(0.05, channel.put, (7,)).start()
    assert channel.get(2.0) == 7


def test_fifo_channel_keeps_order():
    channel: FifoChannel[int] = FifoChannel()
    for value in range(3):
        channel.put(value)
    assert [channel.get(0), channel.get(0), channel.get(0), channel.get(0)] == [0, 1, 2, None]
    bounded: FifoChannel[int] = FifoChannel(limit=2)
    for value in range(5):
        bounded.put(value)
    assert (bounded.received, [bounded.get(0), bounded.get(0), bounded.get(0)]) == (5, [3, 4, None])


def test_a_policy_set_while_an_offer_is_checked_wins(tmp_path):
    file = tmp_path / "trained.zip"
    file.write_bytes(b"weights")
    holder: list[SwitchablePolicy] = []

    def slow_load(path: str):  # an episode request sets its own policy while the file is loaded
        holder[0].set(ThresholdPolicy(1.0))
        return ThresholdPolicy(1e9)

    policy = SwitchablePolicy(PeriodicPolicy(), slow_load)
    holder.append(policy)
    offer = policy.offer(str(file))
    assert not offer.accepted and "superseded" in offer.reason
    assert policy.next_name == "threshold:1" and policy.propose(np.zeros(6)) is False


def test_lockstep_link_sends_a_command_again_when_its_answer_is_lost(monkeypatch):
    from shared import remote_plant

    monkeypatch.setattr(remote_plant, "RESEND_S", 0.05)

    class LossyWire(Wire):
        """Loses the first send of step 1, as a router restarting under it would."""

        def send(self, command: ArmCommand) -> None:
            if command.step == 1 and not any(c.step == 1 for c in self.sent):
                self.sent.append(command)
                return
            super().send(command)

    wire = LossyWire()
    link = LockstepLink(wire.ports(), episode=5, pose_timeout_s=5.0)
    link.reset(0)
    link.step(np.array([1.0, 2.0, 3.0]))
    start = time.monotonic()
    assert link.step(np.array([4.0, 5.0, 6.0])).tip_mm[0] == 1.0
    assert time.monotonic() - start < 4.0  # a resend 0.05 s later, not the 5 s pose timeout
    assert [c.step for c in wire.sent] == [0, 1, 1]
