"""The plant: the digital twin behind the bus.

Every command on ``plant/command`` is applied on arrival, once, and answered by one ``plant/state``
holding the twin's measurement, as the Arduino starts its steppers when a target arrives.
Lockstep (deterministic, as fast as the agent goes) takes every command in order; on a wall clock
only the newest counts, and when no command has come for 1.5 periods of ``rate_hz`` the twin is
sampled again with the command it holds, then once a period (a mocap keeps streaming, and with lag
or slew on the arm is still moving; the half period of grace keeps a command that is a little late
from racing a held sample, which would advance the effects and the noise by one sample more).
``plant/reset`` returns the arm to its start pose with the episode's noise seed.

Only commands of the episode of the last reset move the arm, each step once, in order: commands
of another episode (a replayed recording, an agent that restarted) are ignored, and logged.
Before the first reset the plant follows the first command's episode.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.shell import POLL_S, SingleWorkerSettings, declare_ready, serve_in_thread
from shared.arm.effects import NonIdealEffects
from shared.arm.kinematics import check_steps
from shared.arm.params import ArmParams
from shared.arm.plant import TipMeasurement
from shared.arm.twin import SimArm
from shared.bus import Bus, Publisher, Request, Subscription, open_bus
from shared.errors import EtdeepcError, InputError
from shared.limits import Seed
from shared.messages import ArmCommand, ArmState, Clock, ResetRequest
from shared.topics import COMMAND, RESET, STATE
from shared.wire import branch_name, vec3

log = logging.getLogger(__name__)

HOLD_GRACE = 1.5  # periods after an answer before the held command is sampled: a command due on the
# same clock, a little late, must not race a held sample (which advances the effects and the noise)


class PlantSettings(SingleWorkerSettings):
    """Settings of the plant service (env prefix ETDEEPC_PLANT_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_PLANT_", cli_prog_name="python -m services.plant")

    arm: Literal["twin", "serial"] = Field("twin", description="the digital twin, or the Arduino serial bridge")
    serial_port: str = Field("/dev/ttyACM0", description="serial device of the Arduino (arm = serial)")
    baud_rate: int = Field(1_000_000, gt=0, description="serial speed of the Arduino firmware (arm = serial)")
    clock: Clock = Field(
        "lockstep", description="answer every command in order, or the newest one and stream the state on a clock")
    rate_hz: float = Field(4.0, gt=0, description="wall clock: sample the held command again 1.5 periods of "
                                                  "this rate after an answer or a reset, then once a period, Hz")
    seed: Seed = Field(0, description="measurement-noise seed until the first reset")
    effects: NonIdealEffects = Field(NonIdealEffects(), description="opt-in non-ideal effects of the twin")


class TwinPlant:
    """The twin and its bookkeeping, shared by the reset thread and the command loop."""

    def __init__(self, settings: PlantSettings, states: Publisher[ArmState],
                 now: Callable[[], float] = time.monotonic) -> None:
        self.arm = SimArm(ArmParams(), settings.effects, seed=settings.seed)
        self.clock = settings.clock
        self.states = states
        self.lock = threading.Lock()
        self.episode: int | None = None  # of the last reset; None until the first
        self.applied = np.zeros(3)
        self.last_step = -1
        self.last_answer: ArmState | None = None  # the state that answered the last command applied
        self.now = now  # the time source, s
        self.published_at: float | None = None  # time of the last state; None before any
        self.held = False  # the last state was a held sample, not an answer or a reset
        self.ignored = 0
        self._warned = False

    def reset(self, request: Request[ResetRequest, ArmState]) -> None:
        """Start pose with the requested seed; reply and publish it (step -1)."""
        with self.lock:
            start = self.arm.reset(request.message.seed)
            self.episode, self.applied, self.last_step = request.message.episode, np.zeros(3), -1
            self.last_answer = None
            state = self._state(-1, start)
            self._warned = False
            self._publish(state, held=False)
        request.reply(state)

    def apply(self, command: ArmCommand, bus: Bus) -> bool:
        """Apply ``command`` and publish the measurement that answers it; False when it is ignored:
        out of the actuator range (reported), of another episode, or not after the last step applied.
        In lockstep a repeat of the last command applied (a link that lost its answer sends it again)
        gets that answer again, and the twin does not step."""
        try:
            steps = check_steps(np.asarray(command.motor_steps), self.arm.params.actuator, "motor_steps")
        except InputError as exc:
            bus.report(exc, bus.key(COMMAND), "invalid_command")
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
            self.applied, self.last_step = steps, command.step
            self.last_answer = self._state(command.step, self.arm.step(steps))
            self._publish(self.last_answer, held=False)
        return True

    def hold_due(self, period_s: float) -> float | None:
        """When the held command is to be sampled: ``HOLD_GRACE`` periods after an answer or a reset,
        one period after a held sample; None before the first command or reset."""
        if self.published_at is None:
            return None
        return self.published_at + period_s * (1.0 if self.held else HOLD_GRACE)

    def hold(self, period_s: float) -> None:
        """Sample the twin again with the command it holds and publish that (labelled with the last
        step applied), once :meth:`hold_due`; nothing before the first command or reset."""
        with self.lock:
            due = self.hold_due(period_s)
            if due is not None and self.now() >= due:
                self._publish(self._state(self.last_step, self.arm.step(self.applied)), held=True)

    def _publish(self, state: ArmState, held: bool) -> None:
        """Send ``state`` (under the lock: states leave in the order they were measured)."""
        self.published_at, self.held = self.now(), held
        self.states.put(state)

    def _ignore(self, command: ArmCommand) -> None:
        self.ignored += 1
        level = logging.DEBUG if self._warned else logging.WARNING
        self._warned = True
        log.log(level, "ignored the command of episode %d step %d: the plant is at episode %d step %d "
                "(%d ignored so far; further ones are logged at DEBUG until the next reset)",
                command.episode, command.step, self.episode, self.last_step, self.ignored)

    def _state(self, step: int, measured: TipMeasurement) -> ArmState:
        return ArmState(episode=self.episode, step=step, motor_steps=vec3(self.applied),
                        sim_tip_mm=vec3(measured.tip_mm), fresh=measured.fresh,
                        fk_branch=branch_name(measured.fk_branch), clock=self.clock)


def run(settings: PlantSettings, stop: threading.Event) -> int:
    """Serve the twin until ``stop``."""
    if settings.arm == "serial":
        raise EtdeepcError("the serial bridge to the Arduino is not part of this build yet; use --arm twin")
    with open_bus(settings, "plant") as bus:
        plant = TwinPlant(settings, bus.publisher(STATE))
        commands = bus.fifo(COMMAND) if settings.clock == "lockstep" else bus.latest(COMMAND)
        resets = bus.serve(RESET)
        reset_thread = serve_in_thread(resets, plant.reset, stop)
        declare_ready(bus, settings)
        log.info("plant (%s, %s) ready on %s", settings.arm, settings.clock, bus.key(COMMAND))
        try:
            period_s = None if settings.clock == "lockstep" else 1.0 / settings.rate_hz
            _serve_commands(plant, commands, bus, period_s, stop)
        finally:
            stop.set()
            reset_thread.join()  # no thread of ours outlives the session
    return 0


def _serve_commands(plant: TwinPlant, commands: Subscription[ArmCommand], bus: Bus, period_s: float | None,
                    stop: threading.Event) -> None:
    """Apply commands as they come; with ``period_s`` (the wall-clock period), sample the held command again
    whenever nothing has been published for a while (:meth:`TwinPlant.hold_due`)."""
    while not stop.is_set():
        due = None if period_s is None else plant.hold_due(period_s)
        wait = POLL_S if due is None else min(POLL_S, max(0.0, due - plant.now()))
        command = commands.recv(wait)
        if command is not None:
            plant.apply(command, bus)
        elif due is not None and plant.now() >= due:
            plant.hold(period_s)  # checks the time again: a reset may have published meanwhile
