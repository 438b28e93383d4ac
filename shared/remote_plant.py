"""The arm as the agent sees it across the bus: a :class:`shared.arm.plant.Plant` made of messages.

The agent runs the core's :func:`shared.episode.run_episode` against one of these links, so the
distributed loop is the in-process loop with the plant call replaced:

* :class:`LockstepLink`: each command is answered by the tip pose of that very step (the plant
  applies it, the mocap measures it). Deterministic: a run reproduces the in-process run exactly.
  A command left unanswered for :data:`RESEND_S` is sent again.
* :class:`WallClockLink`: commands go out on the control clock (``rate_hz``, 4 Hz in the paper);
  each step reads the newest pose a fixed ``settle_s`` after its command, as the hardware host does.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from shared.arm.plant import TipMeasurement
from shared.errors import EtdeepcError, InputError
from shared.messages import ArmCommand, ArmState, ResetRequest, TipPose
from shared.wire import measurement, vec3

STOP_POLL_S = 0.1  # how often a link waiting for a pose looks at its stop flag
# Lockstep: a command whose pose has not come within this long is sent again (a router restarted
# meanwhile loses what it was carrying). The plant answers a repeat of its last command with the
# state it answered before, without stepping the twin, so a repeat changes no result.
RESEND_S = 1.0
PoseWait = Callable[[Callable[[TipPose], bool] | None, float], TipPose | None]


class PlantTimeoutError(EtdeepcError):
    """The plant (or the mocap) did not answer in time."""


class EpisodeCancelledError(EtdeepcError):
    """The agent was asked to stop during an episode."""


def _check(stop: threading.Event | None, episode: int, step: int) -> None:
    if stop is not None and stop.is_set():
        raise EpisodeCancelledError(f"episode {episode} cancelled before step {step}: the agent is stopping")


@dataclass
class PlantPorts:
    """The transport behind a link.

    Attributes:
        reset: sends a reset request and returns the plant's reply (raises TimeoutError or an EtdeepcError).
        send: publishes one command.
        wait_pose: next tip pose accepted by a predicate within a timeout (s), or None.
    """

    reset: Callable[[ResetRequest], ArmState]
    send: Callable[[ArmCommand], None]
    wait_pose: PoseWait


class LockstepLink:
    """Plant protocol over the bus, one pose per command (see the module docstring)."""

    def __init__(self, ports: PlantPorts, episode: int, pose_timeout_s: float,
                 stop: threading.Event | None = None, steps: int | None = None) -> None:
        self.ports, self.episode, self.pose_timeout_s, self.stop = ports, episode, pose_timeout_s, stop
        self.steps = steps  # the episode's length, told the plant with the reset
        self.t = 0

    def reset(self, seed: int | None = None) -> TipMeasurement:
        """Reset the plant with ``seed`` and return the start pose as measured by the mocap."""
        self.ports.reset(ResetRequest(episode=self.episode, seed=seed, steps=self.steps))
        self.t = 0
        return self._pose(-1)

    def step(self, steps: np.ndarray) -> TipMeasurement:
        """Send u_t and wait for the pose that answers it (:class:`EpisodeCancelledError` once ``stop`` is set)."""
        _check(self.stop, self.episode, self.t)
        command = ArmCommand(episode=self.episode, step=self.t, motor_steps=vec3(steps))
        self.ports.send(command)
        pose = self._pose(self.t, command)
        self.t += 1
        return pose

    def _pose(self, step: int, command: ArmCommand | None = None) -> TipMeasurement:
        """The pose of ``step``, sending ``command`` again every :data:`RESEND_S` without it; a stop
        request ends the wait within ``STOP_POLL_S``."""
        now = time.monotonic()
        deadline, resend_at = now + self.pose_timeout_s, now + RESEND_S
        while True:
            left = deadline - time.monotonic()
            pose = self.ports.wait_pose(lambda p: p.episode == self.episode and p.step == step,
                                        max(0.0, min(left, RESEND_S if self.stop is None else STOP_POLL_S)))
            if pose is not None:
                return measurement(pose)
            _check(self.stop, self.episode, step)
            if command is not None and time.monotonic() >= resend_at:
                self.ports.send(command)
                resend_at = time.monotonic() + RESEND_S
            if time.monotonic() >= deadline:
                raise PlantTimeoutError(
                    f"no tip pose for episode {self.episode} step {step} within {self.pose_timeout_s:g} s")

    def close(self) -> None:
        """Nothing to release."""


def settle_time(settle_s: float | None, rate_hz: float) -> float:
    """The wait (s) between a command and its pose on a ``rate_hz`` clock: ``settle_s``, or by default
    min(0.1 s, half the period); :class:`InputError` unless it lies within the control period."""
    settle_s = min(0.1, 0.5 / rate_hz) if settle_s is None else settle_s
    if not 0.0 <= settle_s < 1.0 / rate_hz:
        raise InputError("settle_s", f"{settle_s:g} s must lie in [0, {1.0 / rate_hz:g}) s, the control period")
    return settle_s


class WallClockLink:
    """Plant protocol on a wall clock, as the hardware host loop: send u_t, wait ``settle_s``, read the
    newest pose, then wait for the next tick of the control clock (``rate_hz``).

    A fixed delay between command and measurement (the reference host waits about 0.1 s; default
    min(0.1 s, half the period)) keeps the pose fresh even when a step's computation runs late; a
    pose that has not arrived is held (``fresh=False``), until none has come for
    ``pose_timeout_s``: then the plant is taken for dead (:class:`PlantTimeoutError`).

    ``late_steps`` counts the steps that ended after their period (a slow solve stretches the clock:
    the next tick is taken from the late end, not kept by shortening the next period), and
    ``held_poses`` the steps that had to hold the last pose.
    """

    def __init__(self, ports: PlantPorts, episode: int, rate_hz: float, pose_timeout_s: float,
                 settle_s: float | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, stop: threading.Event | None = None,
                 steps: int | None = None) -> None:
        settle_s = settle_time(settle_s, rate_hz)
        self.ports, self.episode, self.pose_timeout_s = ports, episode, pose_timeout_s
        self.steps = steps  # the episode's length, told the plant with the reset
        self.period_s, self.settle_s = 1.0 / rate_hz, settle_s
        self.clock, self.sleep, self.stop = clock, sleep, stop
        self.t = 0
        self.next_tick = 0.0
        self.last: TipMeasurement | None = None
        self.last_fresh_at = 0.0
        self.late_steps = 0
        self.held_poses = 0

    def reset(self, seed: int | None = None) -> TipMeasurement:
        """Reset the plant and wait for its first pose of this episode."""
        self.ports.reset(ResetRequest(episode=self.episode, seed=seed, steps=self.steps))
        pose = self.ports.wait_pose(lambda p: p.episode == self.episode, self.pose_timeout_s)
        if pose is None:
            raise PlantTimeoutError(f"no tip pose after the reset of episode {self.episode}")
        self.t, self.next_tick, self.last = 0, self.clock(), measurement(pose)
        self.last_fresh_at = self.next_tick
        self.late_steps = self.held_poses = 0
        return self.last

    def step(self, steps: np.ndarray) -> TipMeasurement:
        """Send u_t, read the newest pose ``settle_s`` later (held if none), return at the next tick."""
        _check(self.stop, self.episode, self.t)
        self.ports.send(ArmCommand(episode=self.episode, step=self.t, motor_steps=vec3(steps)))
        self.t += 1
        self._sleep_until(self.clock() + self.settle_s)
        pose = self.ports.wait_pose(lambda p: p.episode == self.episode, 0.0)
        if pose is not None:
            self.last, self.last_fresh_at = measurement(pose), self.clock()
        elif self.clock() - self.last_fresh_at > self.pose_timeout_s:
            raise PlantTimeoutError(f"no tip pose for episode {self.episode} in the last {self.pose_timeout_s:g} s "
                                    f"(step {self.t - 1})")
        elif self.last is not None:
            self.last = TipMeasurement(self.last.tip_mm, fresh=False, fk_branch=None)
            self.held_poses += 1
        now, due = self.clock(), self.next_tick + self.period_s
        self.late_steps += now > due
        self.next_tick = max(due, now)  # a late step does not shorten the next
        self._sleep_until(self.next_tick)
        return self.last

    def _sleep_until(self, when: float) -> None:
        wait = when - self.clock()
        if wait > 0:
            self.sleep(wait)

    def close(self) -> None:
        """Nothing to release."""
