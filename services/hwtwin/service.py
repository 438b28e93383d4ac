"""The real arm's stand-in as a process: the hardware path without the hardware.

It serves the Arduino firmware's twin on a pseudo-terminal and an OptiTrack stand-in streaming
the tip where the firmware's steppers stand (:class:`shared.hw.arm_stand_in.ArmStandIn`). Point
the plant at its serial device (``--arm serial --serial-port <device>``) and the mocap at its
NatNet command port (``--source natnet``); both are logged, and written to ``--ready-file`` as
JSON (``serial_port``, ``natnet_command_port``) once both are served. It is not on the bus: the
arm it stands in for is not either.
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationInfo, field_validator
from pydantic_settings import SettingsConfigDict

from services.shell import ProcessSettings
from services.shell import main as service_main
from shared.files import write_text_atomically
from shared.hw.arduino import ACCEL_STEPS_S2, MAX_SPEED_STEPS_S
from shared.hw.arm_stand_in import ArmStandIn
from shared.hw.natnet import COMMAND_PORT, DATA_PORT, MULTICAST_GROUP, parse_version
from shared.hw.natnet_twin import BitstreamReply
from shared.limits import Seed

log = logging.getLogger(__name__)


class HardwareTwinSettings(ProcessSettings):
    """Settings of the arm's stand-in (env prefix ETDEEPC_HWTWIN_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_HWTWIN_", cli_prog_name="python -m services.hwtwin")

    boot_s: float = Field(1.5, ge=0, le=60, description="the board's bootloader time after each open of its port, s")
    stepper_speed_steps_s: float = Field(MAX_SPEED_STEPS_S, gt=0, description="the steppers' top speed, steps/s")
    stepper_accel_steps_s2: float = Field(ACCEL_STEPS_S2, gt=0, description="the steppers' acceleration, steps/s^2")
    seed: Seed = Field(0, description="seed of the measurement noise of the streamed tip")
    natnet_version: Literal["3.0", "3.1", "4.0", "4.1"] = Field(
        "4.1", description="native NatNet version: what the server info names (and what it streams, by default)")
    natnet_bitstream: Literal["3.0", "3.1", "4.0", "4.1"] | None = Field(
        None, description="NatNet version streamed and named in the bitstream reply, at most natnet_version (as "
                          "Motive's may be set lower); default: natnet_version")
    natnet_bitstream_reply: BitstreamReply = Field(
        "answer", description="answer the bitstream query, or act as an older server: unrecognized (say so) or "
                              "silent (no reply)")
    natnet_bitstream_delay_s: float = Field(0.0, ge=0, le=60, description="how long the bitstream reply takes "
                                                                          "(a busy server), s")
    natnet_rate_hz: float = Field(120.0, gt=0, le=1000, description="frame rate of the stream, Hz")
    natnet_transport: Literal["multicast", "unicast"] = Field(
        "unicast", description="stream to the multicast group, or to each client that connected")
    natnet_address: str = Field("127.0.0.1", description="address the NatNet command port listens on")
    natnet_command_port: int = Field(COMMAND_PORT, ge=0, lt=65536,
                                     description="NatNet command port (UDP; 0: any free one)")
    natnet_group: str = Field(MULTICAST_GROUP, description="multicast group of the stream")
    natnet_data_port: int = Field(DATA_PORT, gt=0, lt=65536, description="multicast data port (UDP)")
    natnet_interface: str = Field("127.0.0.1", description="outgoing interface address of the multicast")
    rigid_body_id: int = Field(1, ge=0, description="streaming id of the tip's rigid body")
    ready_file: Path | None = Field(None, description="write the serial device and the NatNet command port here "
                                                      "(JSON) once both are served")

    @field_validator("natnet_bitstream")
    @classmethod
    def _not_above_the_native_version(cls, value: str | None, info: ValidationInfo) -> str | None:
        native = info.data.get("natnet_version")  # absent when it failed its own check
        if value is not None and native is not None and parse_version(value) > parse_version(native):
            raise ValueError(f"NatNet {value} is above the native natnet_version {native}")
        return value


def stand_in(settings: HardwareTwinSettings) -> ArmStandIn:
    """The stand-in the settings describe (not entered yet)."""
    natnet = {"version": settings.natnet_version, "bitstream": settings.natnet_bitstream,
              "bitstream_reply": settings.natnet_bitstream_reply,
              "bitstream_delay_s": settings.natnet_bitstream_delay_s, "rate_hz": settings.natnet_rate_hz,
              "rigid_body_id": settings.rigid_body_id, "transport": settings.natnet_transport,
              "address": settings.natnet_address, "command_port": settings.natnet_command_port,
              "group": settings.natnet_group, "data_port": settings.natnet_data_port,
              "interface": settings.natnet_interface}
    return ArmStandIn(seed=settings.seed, boot_s=settings.boot_s, max_speed_steps_s=settings.stepper_speed_steps_s,
                      accel_steps_s2=settings.stepper_accel_steps_s2, natnet=natnet)


def run(settings: HardwareTwinSettings, stop: threading.Event) -> int:
    """Serve the stand-in until ``stop``."""
    with stand_in(settings) as arm:
        log.info("firmware twin on %s (the plant's --serial-port); NatNet %d.%d (native %d.%d) %s from %s:%d (the "
                 "mocap's --natnet-server and --natnet-command-port)", arm.port, *arm.mocap.bitstream,
                 *arm.mocap.version, settings.natnet_transport, settings.natnet_address, arm.command_port)
        if settings.ready_file is not None:
            write_text_atomically(settings.ready_file, json.dumps(
                {"serial_port": arm.port, "natnet_command_port": arm.command_port}))
        stop.wait()
        log.info("served %d commands since the last boot (%d boots), %d NatNet frames", arm.board.commands,
                 arm.board.boots, arm.mocap.frames_sent)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m services.hwtwin``."""
    return service_main(HardwareTwinSettings, run, argv)
