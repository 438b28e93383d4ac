"""The agent: the event-triggered SVD-DeePC loop of the core, driving the plant over the bus.

Inputs: tip poses (``mocap/tip``, latest value), solver replies (``solver/solve`` under a
deadline), episode requests (``agent/run``) and announced policies (``trainer/policy``). Outputs:
commands (``plant/command``), one decision per step (``agent/decision``: a_t, delta_t, reason,
solve time, solve error, buffer left), the episode summary (``agent/episode``) and the verdict on
each announced policy (``agent/policy``). A failed or late solve keeps the buffer (the loop's
rule) and the decision message says why.
"""

from __future__ import annotations

import logging
import threading
import time

from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from services.shell import POLL_S, SingleWorkerSettings, answer_requests, declare_ready, settle_heap
from shared.agent_episode import AgentPorts, EpisodePlan, NonFiniteMetricsError, run_remote_episode
from shared.arm.params import ArmParams
from shared.bus import Bus, Request, Subscription, open_bus
from shared.codec import RemoteError
from shared.deepc.config import DeePCConfig
from shared.errors import EtdeepcError, InputError
from shared.limits import MAX_EPISODE_STEPS, MAX_RHO, MAX_WAIT_S, Seed, WaitSeconds
from shared.messages import (
    Clock,
    EpisodeRequest,
    EpisodeSummary,
    PolicyAnnouncement,
    PolicyStatus,
)
from shared.policy_spec import parse_policy
from shared.policy_swap import SwitchablePolicy
from shared.reference_files import check_spec
from shared.remote_plant import EpisodeCancelledError, PlantPorts, PlantTimeoutError, settle_time
from shared.topics import COMMAND, DECISION, EPISODE, POLICY, POLICY_STATUS, RESET, RUN, SOLVE, TIP, ServiceName
from shared.trigger.policies import TriggerPolicy

log = logging.getLogger(__name__)

POSE_QUEUE = 1024  # lockstep: tip poses kept unread; a step reads its own within milliseconds of its arrival
LOCKSTEP_DEADLINE_S = 1.0  # default solve deadline in lockstep, s
SOLVER_WAIT_S = 1.0  # before an episode, how long at least to wait for the session to know a solver, s


class AgentSettings(SingleWorkerSettings):
    """Settings of the agent service (env prefix ETDEEPC_AGENT_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_AGENT_", cli_prog_name="python -m services.agent")

    policy: str = Field("periodic", description="periodic | threshold:<mm> | <policy file .zip>")
    reference: str = Field("circle", description="circle | multistep | file:<path.csv>")
    steps: int = Field(200, ge=1, le=MAX_EPISODE_STEPS, description="episode length, samples")
    seed: Seed = Field(0, description="measurement-noise seed of the plant for an episode")
    rho: float = Field(0.5, ge=0, le=MAX_RHO, description="trigger penalty of the reported return")
    clock: Clock = Field("lockstep", description="must match the plant's clock")
    rate_hz: float = Field(4.0, gt=0, description="control rate of the wall clock, Hz")
    settle_s: float | None = Field(None, ge=0, le=MAX_WAIT_S,
                                   description="wall clock: wait after a command before reading the "
                                   "pose, s (None: 0.1 s or half the period, whichever is shorter)")
    solve_deadline_s: WaitSeconds | None = Field(
        None, description="a solve not answered by then counts as failed, s (None: 1 s in lockstep; on a wall "
        "clock half of what a step leaves after its settle time, so that a late solve cannot make the step late)")
    pose_timeout_s: WaitSeconds = Field(5.0, description="give up an episode when the plant is silent this long, s")
    reset_timeout_s: WaitSeconds = Field(60.0, description="how long the plant may take to reset, s (the real arm "
                                         "homes first: a full-range move takes 32 s at the firmware's 100 steps/s)")
    autostart: int = Field(0, ge=0, description="episodes to run on start-up, once `require` are alive")
    require: list[ServiceName] = Field(["plant", "mocap", "solver"], description="services awaited before autostart")
    peer_timeout_s: WaitSeconds = Field(60.0, description="how long to wait for `require`, s")
    exit_when_done: bool = Field(False, description="exit after the autostart episodes")

    @model_validator(mode="after")
    def _fit_the_clock(self) -> AgentSettings:
        """On a wall clock the pose is read within the control period (else every episode would fail);
        an unset solve deadline is set for the clock."""
        if self.clock == "wallclock":
            try:
                left = self.time_left_s()
            except InputError as exc:
                raise ValueError(str(exc)) from None
            if self.solve_deadline_s is None:
                self.solve_deadline_s = 0.5 * left
        elif self.solve_deadline_s is None:
            self.solve_deadline_s = LOCKSTEP_DEADLINE_S
        return self

    def time_left_s(self) -> float:
        """Wall clock: what a step leaves for its work (the solve above all) after its settle time, s."""
        return 1.0 / self.rate_hz - settle_time(self.settle_s, self.rate_hz)

    def late_solve_warning(self) -> str | None:
        """Why a solve that takes its whole deadline would make a wall-clock step late, or None."""
        if self.clock != "wallclock" or self.solve_deadline_s < (left := self.time_left_s()):
            return None
        return (f"solve_deadline_s {self.solve_deadline_s:g} s is not shorter than the {left:g} s a step of the "
                f"{self.rate_hz:g} Hz clock leaves after its settle time: a slow solve will make steps late "
                "(the clock stretches) instead of the plan buffer supplying them")


class Agent:
    """Episode runner and policy holder of one agent process."""

    def __init__(self, settings: AgentSettings, bus: Bus, stop: threading.Event | None = None,
                 policy: TriggerPolicy | None = None) -> None:
        self.settings, self.bus, self.stop = settings, bus, stop
        self.policy = SwitchablePolicy(policy or checked_start(settings))
        # lockstep waits for the pose of each step: in a latest-value channel a pose of another episode
        # (a replay) arriving just after it would replace it before it is read, and the step would time out.
        # Bounded, so that poses nobody reads between episodes cannot pile up.
        tips: Subscription = bus.fifo(TIP, POSE_QUEUE) if settings.clock == "lockstep" else bus.latest(TIP)
        commands, decisions = bus.publisher(COMMAND), bus.publisher(DECISION)
        reset = bus.client(RESET, settings.reset_timeout_s)
        self.solver = bus.client(SOLVE, settings.solve_deadline_s)
        self.ports = AgentPorts(plant=PlantPorts(reset=reset.call, send=commands.put, wait_pose=tips.recv_where),
                                solve=self.solver.call, publish_decision=decisions.put,
                                solve_deadline_s=settings.solve_deadline_s)
        self.summaries = bus.publisher(EPISODE, express=False)
        self.statuses = bus.publisher(POLICY_STATUS, express=False)
        self.announcements: Subscription[PolicyAnnouncement] = bus.fifo(POLICY)
        self.config = DeePCConfig()  # the solver's windows T_ini and N
        self.next_episode = time.time_ns() // 1000  # unique across restarts, so stale poses never match

    def run_episode(self, request: EpisodeRequest) -> EpisodeSummary:
        """One episode; unset request fields take the settings. A request with a bad policy or
        reference (:class:`InputError` naming it) changes nothing."""
        s = self.settings
        plan = EpisodePlan(reference=request.reference or s.reference, steps=request.steps or s.steps,
                           seed=s.seed if request.seed is None else request.seed,
                           rho=s.rho if request.rho is None else request.rho, clock=s.clock, rate_hz=s.rate_hz,
                           settle_s=s.settle_s, pose_timeout_s=s.pose_timeout_s)
        policy = parse_policy(request.policy) if request.policy is not None else None
        reference = check_spec(plan.reference, ArmParams(), plan.steps)
        if policy is not None:
            self.policy.set(policy)
        episode, self.next_episode = self.next_episode, self.next_episode + 1
        if not self.solver.wait_for_server(max(s.solve_deadline_s, SOLVER_WAIT_S)):
            log.warning("episode %d: no solver on %s; every step without a plan holds the last command",
                        episode, self.solver.key)
        if s.freeze_heap:
            settle_heap()  # what the last episode and a newly loaded policy left, before the first step
        log.info("episode %d: %s on %s, %d steps, seed %s", episode, self.policy.next_name, plan.reference,
                 plan.steps, plan.seed)
        summary, _ = run_remote_episode(self.ports, self.policy, plan, episode, self.config, self.stop, reference)
        self.summaries.put(summary)
        log.info("episode %d: RMSE %.4f mm, trigger rate %.3f, %d solve failures, %.2f s", episode,
                 summary.rmse_mm, summary.trigger_rate, summary.solve_failures, summary.wall_time_s)
        return summary

    def handle(self, request: Request[EpisodeRequest, EpisodeSummary]) -> None:
        """Answer an ``agent/run`` request with the summary (a silent or failing plant is a ``plant``
        error, and so is an episode whose metrics a far-off pose made non-finite; an episode cut short by
        a stop request is ``cancelled``)."""
        try:
            summary = self.run_episode(request.message)
        # the reset's reply is late or an error, or a pose so far off that the metrics overflowed
        except (PlantTimeoutError, TimeoutError, RemoteError, NonFiniteMetricsError) as exc:
            log.error("episode failed: %s", exc)
            request.fail("plant", str(exc))
            return
        except EpisodeCancelledError as exc:
            log.info("%s", exc)
            request.fail("cancelled", str(exc))
            return
        request.reply(summary)

    def autostart(self, episodes: int, then_serve: bool) -> None:
        """Run ``episodes`` start-up episodes. A failed one is logged and, when the agent goes on
        serving (``then_serve``), passed over; otherwise it is raised, for the exit status."""
        for _ in range(episodes):
            if self.stop is not None and self.stop.is_set():
                return
            try:
                self.run_episode(EpisodeRequest())
            except EpisodeCancelledError as exc:
                log.info("%s", exc)
            except (EtdeepcError, TimeoutError) as exc:
                if not then_serve:
                    raise
                log.error("start-up episode failed: %s", exc)

    def watch_policies(self, stop: threading.Event) -> None:
        """Validate every announced policy (blocking loads happen here, not in the loop)."""
        while not stop.is_set():
            announcement = self.announcements.recv(POLL_S)
            if announcement is None:
                continue
            offer = self.policy.offer(announcement.path, announcement.sha256)
            if offer.accepted:
                log.info("policy %s accepted (%s rho %g seed %d); in use from the next step", announcement.path,
                         announcement.algorithm, announcement.rho, announcement.seed)
            else:
                log.warning("policy %s rejected: %s; keeping %s", announcement.path[:200], offer.reason,
                            self.policy.next_name)
            self.statuses.put(PolicyStatus(path=announcement.path, accepted=offer.accepted,
                                           active_policy=self.policy.next_name, reason=offer.reason))


def checked_start(settings: AgentSettings) -> TriggerPolicy:
    """The start-up policy, once it and the default reference are known to be good (else an
    :class:`InputError` naming ``policy`` or ``reference``)."""
    policy = parse_policy(settings.policy)
    check_spec(settings.reference, ArmParams(), settings.steps)
    return policy


def run(settings: AgentSettings, stop: threading.Event) -> int:
    """Serve episode requests (and run ``autostart`` episodes) until ``stop``."""
    policy = checked_start(settings)  # bad settings are named before the session is tried
    if warning := settings.late_solve_warning():
        log.warning("%s", warning)
    with open_bus(settings, "agent") as bus:
        agent = Agent(settings, bus, stop, policy)
        runs = bus.serve(RUN)
        watcher = threading.Thread(target=agent.watch_policies, args=(stop,), name="policies")
        watcher.start()
        try:
            declare_ready(bus, settings)
            log.info("agent ready (%s, %s)", agent.policy.name, settings.clock)
            serve = not (settings.autostart and settings.exit_when_done)
            if settings.autostart and bus.wait_alive(settings.require, settings.peer_timeout_s, stop):
                agent.autostart(settings.autostart, then_serve=serve)
            if serve:
                answer_requests(runs, agent.handle, stop)
        finally:
            stop.set()
            watcher.join()  # no thread of ours outlives the session
    return 0
