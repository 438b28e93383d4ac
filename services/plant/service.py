"""The plant: the digital twin behind the bus.

Lockstep (deterministic, as fast as the agent goes): every command on ``plant/command`` is applied
once, in order, and answered by one ``plant/state`` holding the twin's measurement. Wall clock:
the twin is sampled at ``rate_hz`` with the newest command, like the motors holding their last
target. ``plant/reset`` returns the arm to its start pose with the episode's noise seed.
"""

from __future__ import annotations

import logging
import threading
import time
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
from shared.messages import ArmCommand, ArmState, ResetRequest
from shared.topics import COMMAND, RESET, STATE
from shared.wire import branch_name, vec3

log = logging.getLogger(__name__)


class PlantSettings(SingleWorkerSettings):
    """Settings of the plant service (env prefix ETDEEPC_PLANT_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_PLANT_", cli_prog_name="python -m services.plant")

    arm: Literal["twin", "serial"] = Field("twin", description="the digital twin, or the Arduino serial bridge")
    serial_port: str = Field("/dev/ttyACM0", description="serial device of the Arduino (arm = serial)")
    baud_rate: int = Field(1_000_000, gt=0, description="serial speed of the Arduino firmware (arm = serial)")
    clock: Literal["lockstep", "wallclock"] = Field("lockstep", description="answer each command, or sample on a clock")
    rate_hz: float = Field(4.0, gt=0, description="sample rate of the wall clock, Hz")
    seed: int = Field(0, description="measurement-noise seed until the first reset")
    effects: NonIdealEffects = Field(NonIdealEffects(), description="opt-in non-ideal effects of the twin")


class TwinPlant:
    """The twin and its bookkeeping, shared by the reset thread and the command loop."""

    def __init__(self, settings: PlantSettings, states: Publisher[ArmState]) -> None:
        self.arm = SimArm(ArmParams(), settings.effects, seed=settings.seed)
        self.clock = settings.clock
        self.states = states
        self.lock = threading.Lock()
        self.episode = 0
        self.applied = np.zeros(3)
        self.last_step = -1

    def reset(self, request: Request[ResetRequest, ArmState]) -> None:
        """Start pose with the requested seed; reply and publish it (step -1)."""
        with self.lock:
            start = self.arm.reset(request.message.seed)
            self.episode, self.applied, self.last_step = request.message.episode, np.zeros(3), -1
            state = self._state(-1, start)
        request.reply(state)
        self.states.put(state)

    def accept(self, command: ArmCommand, bus: Bus) -> bool:
        """Take ``command`` as the one to apply; a command out of the actuator range is reported and ignored."""
        try:
            steps = check_steps(np.asarray(command.motor_steps), self.arm.params.actuator, "motor_steps")
        except InputError as exc:
            bus.report(exc, bus.key(COMMAND), "invalid_command")
            return False
        with self.lock:
            self.episode, self.applied, self.last_step = command.episode, steps, command.step
        return True

    def apply(self, command: ArmCommand, bus: Bus) -> None:
        """Lockstep: apply one command and publish the measurement that answers it."""
        if self.accept(command, bus):
            self.sample()

    def sample(self) -> None:
        """Measure the twin with the command taken last and publish the state."""
        with self.lock:
            state = self._state(self.last_step, self.arm.step(self.applied))
        self.states.put(state)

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
            if settings.clock == "lockstep":
                while not stop.is_set():
                    command = commands.recv(POLL_S)
                    if command is not None:
                        plant.apply(command, bus)
            else:
                _wall_clock(plant, commands, bus, settings.rate_hz, stop)
        finally:
            stop.set()
            reset_thread.join()  # no thread of ours outlives the session
    return 0


def _wall_clock(plant: TwinPlant, commands: Subscription[ArmCommand], bus: Bus, rate_hz: float,
                stop: threading.Event) -> None:
    """Sample at ``rate_hz``: take the newest command until the tick, then measure."""
    period, tick = 1.0 / rate_hz, time.monotonic()
    while not stop.is_set():
        tick += period
        while (remaining := tick - time.monotonic()) > 0 and not stop.is_set():
            command = commands.recv(min(remaining, POLL_S))
            if command is not None:
                plant.accept(command, bus)
        plant.sample()
