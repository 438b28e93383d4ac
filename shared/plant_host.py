"""The plant's side of the bus protocol, for any arm (:class:`shared.arm.plant.Plant`): which
commands move it, and which state answers each.

Every command is applied once, on arrival, and answered by one :class:`ArmState` holding the arm's
measurement, as the Arduino starts its steppers when a target arrives. Only commands of the
episode of the last reset move the arm, each step once, in order: commands of another episode (a
replayed recording, an agent that restarted) are ignored, and logged. Before the first reset the
host follows the first command's episode. In lockstep a repeat of the last command applied (a
link that lost its answer sends it again) gets that answer again, and the arm does not step.

On a wall clock the arm is also sampled again with the command it holds when no command has come
for :data:`HOLD_GRACE` periods, then once a period (a mocap keeps streaming, and with lag or slew
the arm is still moving); the half period of grace keeps a command that is a little late from
racing a held sample, which would advance the effects and the noise by one sample more.

The state holds the motor positions the arm applied (the command, or what the arm reports it
applied: the serial bridge's echo) and the arm's own tip measurement (None from an arm that has
none). A watchdog (:meth:`PlantHost.watchdog`) sends the arm home once when commands stop coming,
with a warning in the middle of an episode and quietly after its last step (when the reset said
the episode's length); held samples then hold home.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from shared.arm.kinematics import check_steps
from shared.arm.params import Actuator
from shared.arm.plant import Plant, TipMeasurement
from shared.errors import InputError
from shared.messages import ArmCommand, ArmState, Clock, ResetRequest
from shared.wire import branch_name, vec3

log = logging.getLogger(__name__)

HOLD_GRACE = 1.5  # periods after an answer before the held command is sampled: a command due on the
# same clock, a little late, must not race a held sample (which advances the effects and the noise)


class PlantHost:
    """An arm and its bookkeeping, shared by the thread answering resets and the command loop.

    Args:
        arm: the arm (the twin, or the serial bridge).
        actuator: its range; a command beyond it is refused (``report``) and moves nothing.
        clock: lockstep (every command in order) or wall clock (the caller passes only the newest).
        publish: sends a state (called under the host's lock, so states leave in the order measured).
        report: told of a refused command.
        now: the time source, s.
        max_abs_steps: a narrower range, steps (e.g. for a first session on the real arm): a command
            beyond it is refused alike, never clipped; None = the actuator's.

    Raises:
        InputError: ``max_abs_steps`` outside 1 .. the actuator's range.
    """

    def __init__(self, arm: Plant, actuator: Actuator, clock: Clock, publish: Callable[[ArmState], None],
                 report: Callable[[InputError], None] = lambda _error: None,
                 now: Callable[[], float] = time.monotonic, max_abs_steps: int | None = None) -> None:
        self.max_abs_steps = check_range_limit(max_abs_steps, actuator)
        self.arm, self.actuator, self.clock = arm, actuator, clock
        self.publish, self.report, self.now = publish, report, now
        self.lock = threading.Lock()
        self.episode: int | None = None  # of the last reset; None until the first
        self.episode_steps: int | None = None  # its length, when the reset said it
        self.applied = np.zeros(3)
        self.last_step = -1
        self.last_answer: ArmState | None = None  # the state that answered the last command applied
        self.published_at: float | None = None  # time of the last state; None before any
        self.held = False  # the last state was a held sample, not an answer or a reset
        self.ignored = 0
        self.commanded_at: float | None = None  # time of the last command applied; None after a reset or homing
        self.homings = 0  # by the watchdog
        self._warned = False

    def reset(self, request: ResetRequest) -> ArmState:
        """Start pose with the requested seed, published (step -1) and returned for the reply."""
        with self.lock:
            start = self.arm.reset(request.seed)
            self.episode, self.applied, self.last_step = request.episode, _applied(start, np.zeros(3)), -1
            self.episode_steps = request.steps
            self.last_answer, self.commanded_at = None, None
            state = self._state(-1, start)
            self._warned = False
            self._publish(state, held=False)
        return state

    def apply(self, command: ArmCommand) -> bool:
        """Apply ``command`` and publish the measurement that answers it; False when it is ignored:
        out of the actuator range or ``max_abs_steps`` (reported), of another episode, not after the last step applied,
        or (lockstep) a repeat of the last one, which gets its answer again."""
        try:
            steps = check_steps(np.asarray(command.motor_steps), self.actuator, "motor_steps")
            if self.max_abs_steps is not None and np.any(np.abs(steps) > self.max_abs_steps):
                raise InputError("motor_steps", f"{steps.tolist()} outside the plant's range +-{self.max_abs_steps} "
                                                "steps (max_abs_steps)")
        except InputError as exc:
            self.report(exc)
            return False
        with self.lock:
            if self.episode is None:
                self.episode = command.episode
            if (self.clock == "lockstep" and self.last_answer is not None and command.episode == self.episode
                    and command.step == self.last_step and np.array_equal(steps, self.applied)):
                self._publish(self.last_answer, held=False)  # a link sent it again: its answer was lost
                return False
            if command.episode != self.episode or command.step <= self.last_step:
                self._ignore(command)
                return False
            measured = self.arm.step(steps)
            self.applied, self.last_step = _applied(measured, steps), command.step
            self.commanded_at = self.now()
            self.last_answer = self._state(command.step, measured)
            self._publish(self.last_answer, held=False)
        return True

    def hold_due(self, period_s: float) -> float | None:
        """When the held command is to be sampled: ``HOLD_GRACE`` periods after an answer or a reset,
        one period after a held sample; None before the first command or reset."""
        if self.published_at is None:
            return None
        return self.published_at + period_s * (1.0 if self.held else HOLD_GRACE)

    def hold(self, period_s: float) -> None:
        """Sample the arm again with the command it holds and publish that (labelled with the last
        step applied), once :meth:`hold_due`; nothing before the first command or reset."""
        with self.lock:
            due = self.hold_due(period_s)
            if due is not None and self.now() >= due:
                measured = self.arm.step(self.applied)
                self.applied = _applied(measured, self.applied)
                self._publish(self._state(self.last_step, measured), held=True)

    def watchdog_due(self, timeout_s: float) -> float | None:
        """When the watchdog is to home the arm: ``timeout_s`` after the last command applied; None
        with ``timeout_s`` 0 (off), before any command, and after a reset or a homing."""
        if timeout_s <= 0 or self.commanded_at is None:
            return None
        return self.commanded_at + timeout_s

    def watchdog(self, timeout_s: float) -> bool:
        """Once :meth:`watchdog_due`, send the arm home (0, 0, 0), log why (a warning mid-episode,
        an info line after the episode's last step: :meth:`episode_over`) and publish the state (a
        held sample, labelled with the last step applied); True when it did. Held samples then hold
        home, until a command of the episode or a reset."""
        with self.lock:
            due = self.watchdog_due(timeout_s)
            if due is None or self.now() < due:
                return False
            if self.episode_over():
                log.info("episode %s ended (step %d, its last): homing the arm", self.episode, self.last_step)
            else:
                log.warning("no command for %g s after step %d of episode %s: homing the arm (the agent stopped "
                            "or died mid-episode)", timeout_s, self.last_step, self.episode)
            measured = self.arm.step(np.zeros(3))
            self.applied, self.commanded_at = _applied(measured, np.zeros(3)), None
            self.homings += 1
            self._publish(self._state(self.last_step, measured), held=True)
        return True

    def episode_over(self) -> bool:
        """Whether the last step of the episode, as its reset gave its length, has been applied."""
        return self.episode_steps is not None and self.last_step >= self.episode_steps - 1

    def _publish(self, state: ArmState, held: bool) -> None:
        self.published_at, self.held = self.now(), held
        self.publish(state)

    def _ignore(self, command: ArmCommand) -> None:
        self.ignored += 1
        level = logging.DEBUG if self._warned else logging.WARNING
        self._warned = True
        log.log(level, "ignored the command of episode %d step %d: the plant is at episode %d step %d "
                "(%d ignored so far; further ones are logged at DEBUG until the next reset)",
                command.episode, command.step, self.episode, self.last_step, self.ignored)

    def _state(self, step: int, measured: TipMeasurement) -> ArmState:
        return ArmState(episode=self.episode, step=step, motor_steps=vec3(self.applied),
                        sim_tip_mm=None if measured.tip_mm is None else vec3(measured.tip_mm), fresh=measured.fresh,
                        fk_branch=branch_name(measured.fk_branch), clock=self.clock)


def check_range_limit(max_abs_steps: int | None, actuator: Actuator) -> int | None:
    """``max_abs_steps`` (steps, or None for the actuator's range) once checked against ``actuator``.

    Raises:
        InputError: not an integer from 1 to ``actuator.max_abs_steps``.
    """
    if max_abs_steps is None:
        return None
    if isinstance(max_abs_steps, bool) or not isinstance(max_abs_steps, int) \
            or not 1 <= max_abs_steps <= actuator.max_abs_steps:
        raise InputError("max_abs_steps", f"must be an integer from 1 to the actuator range "
                                          f"{actuator.max_abs_steps} steps, got {max_abs_steps!r}")
    return max_abs_steps


def _applied(measured: TipMeasurement, command: np.ndarray) -> np.ndarray:
    """The motor positions applied: what the arm reports, else the command."""
    return command if measured.motor_steps is None else np.asarray(measured.motor_steps, dtype=float)
