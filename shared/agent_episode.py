"""One episode of the distributed agent: the core's loop and episode runner over remote ports.

Nothing here is a copy of the core: the loop is :class:`shared.trigger.loop.EventTriggeredLoop`
with a :class:`shared.remote_solve.RemoteSolve` callable, the plant is a link of
:mod:`shared.remote_plant`, and the steps are :func:`shared.episode.run_episode`, so the metrics
are those of ``etdeepc evaluate``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from shared.arm.params import ArmParams
from shared.deepc.config import DeePCConfig
from shared.episode import EpisodeLog, run_episode
from shared.errors import EtdeepcError
from shared.messages import ArmCommand, Clock, EpisodeSummary, SolveReply, SolveRequest, TriggerDecision
from shared.reference_files import by_name
from shared.remote_plant import LockstepLink, PlantPorts, WallClockLink
from shared.remote_solve import RemoteSolve
from shared.trigger.loop import EventTriggeredLoop, StepOutcome
from shared.trigger.policies import TriggerPolicy
from shared.wire import decision

log = logging.getLogger(__name__)


class NonFiniteMetricsError(EtdeepcError):
    """An episode whose metrics overflowed (a tip pose far outside the workspace): no summary can be sent."""


@dataclass(frozen=True)
class EpisodePlan:
    """What to run: reference spec, length, noise seed, reward weight rho and the plant's clock
    (on a wall clock: rate, Hz, and the wait between a command and reading its pose, s)."""

    reference: str = "circle"
    steps: int = 200
    seed: int | None = 0
    rho: float = 0.5
    clock: Clock = "lockstep"
    rate_hz: float = 4.0
    settle_s: float | None = None
    pose_timeout_s: float = 5.0


@dataclass
class AgentPorts:
    """Transport of the agent: the plant's ports, the solver call and the decision publisher."""

    plant: PlantPorts
    solve: Callable[[SolveRequest], SolveReply]
    publish_decision: Callable[[TriggerDecision], None]
    solve_deadline_s: float | None = None  # how long ``solve`` waits for a reply, s (sent with each request)


def run_remote_episode(ports: AgentPorts, policy: TriggerPolicy, plan: EpisodePlan, episode: int,
                       config: DeePCConfig | None = None, stop: threading.Event | None = None,
                       reference: np.ndarray | None = None) -> tuple[EpisodeSummary, EpisodeLog]:
    """Run one episode over the bus; returns the summary message and the per-step log.

    ``reference`` (steps, 3) mm is ``plan.reference`` already built and checked (else it is built here).

    Raises :class:`shared.remote_plant.EpisodeCancelledError` at the next step once ``stop`` is set,
    :class:`NonFiniteMetricsError` when a metric of the finished episode is not finite.
    """
    config = config or DeePCConfig()
    params = ArmParams()
    if reference is None:
        reference = by_name(plan.reference, params, plan.steps)
    remote = RemoteSolve(ports.solve, config.horizon, params.actuator.max_abs_steps, ports.solve_deadline_s)
    loop = EventTriggeredLoop(remote, config)
    decided: list[tuple[int, StepOutcome]] = []  # the step whose command goes out next

    failure_logged = False  # the first failed solve is logged, the others counted (solve_failures)

    def hold(t: int, outcome: StepOutcome) -> None:
        nonlocal failure_logged
        decided.append((t, outcome))
        if outcome.solve_error is not None and not failure_logged:
            failure_logged = True
            log.warning("episode %d: the solve of step %d failed (%s); the plan buffer or the last command supplies "
                        "the inputs, and later failures of this episode are only counted", episode, t,
                        outcome.solve_error)

    def send_then_publish(command: ArmCommand) -> None:
        """The command first, then its decision message: that one is off the control path."""
        ports.plant.send(command)
        for t, outcome in decided:
            ports.publish_decision(decision(outcome, t, episode, policy.name, reference[t]))
        decided.clear()

    plant_ports = replace(ports.plant, send=send_then_publish)
    if plan.clock == "lockstep":
        link = LockstepLink(plant_ports, episode, plan.pose_timeout_s, stop, steps=len(reference))
    else:
        link = WallClockLink(plant_ports, episode, plan.rate_hz, plan.pose_timeout_s, plan.settle_s, stop=stop,
                             steps=len(reference))  # a file's reference is as long as the file

    start = time.perf_counter()
    episode_log = run_episode(link, loop, policy, reference, rho=plan.rho, seed=plan.seed, on_step=hold)
    if isinstance(link, WallClockLink) and (link.late_steps or link.held_poses):
        log.warning("episode %d: %d of %d steps ended after their %g s period (the clock stretched), "
                    "%d held the last pose (none fresh within the settle time)", episode, link.late_steps,
                    len(episode_log.y_mm), link.period_s, link.held_poses)
    metrics = episode_log.metrics()
    if overflowed := [name for name in ("rmse_mm", "rmse_full_mm", "return", "decision_time_s")
                      if not math.isfinite(metrics[name])]:
        raise NonFiniteMetricsError(f"episode {episode}: {', '.join(overflowed)} not finite; a tip pose was far "
                                    "outside the workspace")
    summary = EpisodeSummary(
        episode=episode, policy=policy.name, reference=plan.reference, seed=plan.seed, rho=plan.rho,
        clock=plan.clock, steps=metrics["steps"], rmse_mm=metrics["rmse_mm"], rmse_full_mm=metrics["rmse_full_mm"],
        trigger_rate=metrics["trigger_rate"], decision_time_s=metrics["decision_time_s"],
        return_=metrics["return"], solves=metrics["solves"], solve_failures=metrics["solve_failures"],
        wall_time_s=time.perf_counter() - start)
    return summary, episode_log
