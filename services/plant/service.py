"""The plant: the digital twin behind the bus.

Every command on ``plant/command`` is applied on arrival, once, and answered by one ``plant/state``
holding the twin's measurement (the rules are :class:`shared.plant_host.PlantHost`'s). Lockstep
(deterministic, as fast as the agent goes) takes every command in order; on a wall clock only the
newest counts, and the twin is sampled again with the command it holds when none has come for a
while. ``plant/reset`` returns the arm to its start pose with the episode's noise seed.
"""

from __future__ import annotations

import logging
import threading
from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.shell import POLL_S, SingleWorkerSettings, declare_ready, serve_in_thread
from shared.arm.effects import NonIdealEffects
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.bus import Request, Subscription, open_bus
from shared.errors import EtdeepcError
from shared.limits import Seed
from shared.messages import ArmCommand, ArmState, Clock, ResetRequest
from shared.plant_host import PlantHost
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


def run(settings: PlantSettings, stop: threading.Event) -> int:
    """Serve the twin until ``stop``."""
    if settings.arm == "serial":
        raise EtdeepcError("the serial bridge to the Arduino is not part of this build yet; use --arm twin")
    with open_bus(settings, "plant") as bus:
        params = ArmParams()
        plant = PlantHost(SimArm(params, settings.effects, seed=settings.seed), params.actuator, settings.clock,
                          bus.publisher(STATE).put, lambda exc: bus.report(exc, bus.key(COMMAND), "invalid_command"))
        commands = bus.fifo(COMMAND) if settings.clock == "lockstep" else bus.latest(COMMAND)

        def reset(request: Request[ResetRequest, ArmState]) -> None:
            request.reply(plant.reset(request.message))

        reset_thread = serve_in_thread(bus.serve(RESET), reset, stop)
        declare_ready(bus, settings)
        log.info("plant (%s, %s) ready on %s", settings.arm, settings.clock, bus.key(COMMAND))
        try:
            period_s = None if settings.clock == "lockstep" else 1.0 / settings.rate_hz
            _serve_commands(plant, commands, period_s, stop)
        finally:
            stop.set()
            reset_thread.join()  # no thread of ours outlives the session
    return 0


def _serve_commands(plant: PlantHost, commands: Subscription[ArmCommand], period_s: float | None,
                    stop: threading.Event) -> None:
    """Apply commands as they come; with ``period_s`` (the wall-clock period), sample the held command again
    whenever nothing has been published for a while (:meth:`PlantHost.hold_due`)."""
    while not stop.is_set():
        due = None if period_s is None else plant.hold_due(period_s)
        wait = POLL_S if due is None else min(POLL_S, max(0.0, due - plant.now()))
        command = commands.recv(wait)
        if command is not None:
            plant.apply(command)
        elif due is not None and plant.now() >= due:
            plant.hold(period_s)  # checks the time again: a reset may have published meanwhile
