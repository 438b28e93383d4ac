"""The plant: the digital twin, or the real arm through its Arduino, behind the bus.

Every command on ``plant/command`` is applied on arrival, once, and answered by one ``plant/state``
holding the arm's measurement (the rules are :class:`shared.plant_host.PlantHost`'s). Lockstep
(deterministic, as fast as the agent goes) takes every command in order; on a wall clock only the
newest counts, and the arm is sampled again with the command it holds when none has come for a
while. ``plant/reset`` returns the arm to its start pose with the episode's noise seed.

``--arm serial`` drives the real arm (:class:`shared.hw.serial_arm.SerialArm`), on a wall clock
only: its states carry the motor steps the board echoed and no tip (the mocap measures it). A
watchdog homes it when commands stop mid-episode, the service homes it when it stops, and a lost
link (no echo, the port gone) ends the service with an error naming the port.
"""

from __future__ import annotations

import logging
import threading
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from services.shell import POLL_S, SingleWorkerSettings, declare_ready, serve_in_thread
from shared.arm.effects import NonIdealEffects
from shared.arm.params import ArmParams
from shared.arm.plant import Plant
from shared.arm.twin import SimArm
from shared.bus import Request, Subscription, open_bus
from shared.hw.arduino import ACCEL_STEPS_S2, MAX_SPEED_STEPS_S
from shared.hw.serial_arm import SerialArm, SerialLinkError
from shared.limits import MAX_WAIT_S, Seed, WaitSeconds
from shared.messages import ArmCommand, ArmState, Clock, ResetRequest
from shared.plant_host import PlantHost, check_range_limit
from shared.topics import COMMAND, RESET, STATE

log = logging.getLogger(__name__)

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
    banner_timeout_s: WaitSeconds = Field(
        5.0, description="wait this long for the board's ready line after opening the port (it reboots), s "
                         "(arm = serial)")
    echo_timeout_s: WaitSeconds = Field(0.5, description="a command not echoed within this is a lost link, s "
                                                         "(arm = serial)")
    home_on_exit: bool = Field(True, description="send the arm home (0, 0, 0) when the service stops (arm = serial)")
    watchdog_s: float = Field(2.0, ge=0, le=MAX_WAIT_S,
                              description="home the arm once when no command has come for this long after one was "
                                          "applied (the agent stopped mid-episode), s; 0 = off (arm = serial)")
    stepper_speed_steps_s: float = Field(MAX_SPEED_STEPS_S, gt=0, description="the firmware's stepper top speed, "
                                         "steps/s: times the homing waits of a reset and of a stop (arm = serial)")
    stepper_accel_steps_s2: float = Field(ACCEL_STEPS_S2, gt=0, description="the firmware's stepper acceleration, "
                                          "steps/s^2: times the homing waits (arm = serial)")
    max_abs_steps: int | None = Field(
        None, description="refuse commands beyond +-this many steps (never clipped), e.g. for a first session on "
                          "the real arm; 1 .. the actuator range (3200); none = the actuator range")

    @field_validator("max_abs_steps")
    @classmethod
    def _within_the_actuator(cls, value: int | None) -> int | None:
        return check_range_limit(value, ArmParams().actuator)  # an InputError is a ValueError: named by pydantic

    @model_validator(mode="after")
    def _real_arm_on_a_wall_clock(self) -> PlantSettings:
        if self.arm == "serial" and self.clock != "wallclock":
            raise ValueError(f"clock: the real arm runs on a wall clock, not {self.clock}; use --clock wallclock "
                             "with --arm serial")
        return self


def run(settings: PlantSettings, stop: threading.Event) -> int:
    """Serve the arm until ``stop``.

    Raises:
        SerialLinkError: the serial link failed (no banner, no echo, the port gone).
    """
    params = ArmParams()
    if settings.arm == "serial":
        with SerialArm(settings.serial_port, settings.baud_rate, settings.banner_timeout_s, settings.echo_timeout_s,
                       settings.stepper_speed_steps_s, settings.stepper_accel_steps_s2,
                       home_on_close=settings.home_on_exit) as arm:
            return _serve(settings, arm, params, settings.watchdog_s, stop)
    return _serve(settings, SimArm(params, settings.effects, seed=settings.seed), params, 0.0, stop)


def _serve(settings: PlantSettings, arm: Plant, params: ArmParams, watchdog_s: float, stop: threading.Event) -> int:
    """``arm`` on the bus until ``stop``, or until its link fails (raised once the threads are done)."""
    failed: list[SerialLinkError] = []
    with open_bus(settings, "plant") as bus:
        plant = PlantHost(arm, params.actuator, settings.clock, bus.publisher(STATE).put,
                          lambda exc: bus.report(exc, bus.key(COMMAND), "invalid_command"),
                          max_abs_steps=settings.max_abs_steps)
        commands = bus.fifo(COMMAND) if settings.clock == "lockstep" else bus.latest(COMMAND)

        def reset(request: Request[ResetRequest, ArmState]) -> None:
            try:
                request.reply(plant.reset(request.message))
            except SerialLinkError as exc:  # answered as an internal error; the service ends
                failed.append(exc)
                stop.set()
                raise

        reset_thread = serve_in_thread(bus.serve(RESET), reset, stop)
        declare_ready(bus, settings)
        log.info("plant (%s, %s) ready on %s", settings.arm, settings.clock, bus.key(COMMAND))
        try:
            period_s = None if settings.clock == "lockstep" else 1.0 / settings.rate_hz
            _serve_commands(plant, commands, period_s, watchdog_s, stop)
        finally:
            stop.set()
            reset_thread.join()  # no thread of ours outlives the session
    if failed:
        raise failed[0]
    return 0


def _serve_commands(plant: PlantHost, commands: Subscription[ArmCommand], period_s: float | None,
                    watchdog_s: float, stop: threading.Event) -> None:
    """Apply commands as they come; with ``period_s`` (the wall-clock period), sample the held command again
    whenever nothing has been published for a while (:meth:`PlantHost.hold_due`), and home the arm once
    ``watchdog_s`` (0 = off) after the last command (:meth:`PlantHost.watchdog_due`)."""
    while not stop.is_set():
        due = None if period_s is None else plant.hold_due(period_s)
        homing = plant.watchdog_due(watchdog_s)
        wakes = [t for t in (due, homing) if t is not None]
        wait = min([POLL_S, *(max(0.0, t - plant.now()) for t in wakes)])
        command = commands.recv(wait)
        if command is not None:
            plant.apply(command)
        elif homing is not None and plant.now() >= homing:
            plant.watchdog(watchdog_s)  # checks the time again: a command may have come meanwhile
        elif due is not None and plant.now() >= due:
            plant.hold(period_s)  # checks the time again: a reset may have published meanwhile
