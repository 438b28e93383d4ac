"""The real arm's stand-in, for the hardware path without the hardware.

Three twins in one: the Arduino firmware on a pseudo-terminal (:class:`FirmwareTwin`, which the
serial bridge opens as its port), the static tendon twin (:class:`shared.arm.twin.SimArm`) that
puts the tip where the firmware's steppers stand at that instant, and an OptiTrack stand-in
(:class:`NatNetTwin`) that streams that tip as a rigid body. So the plant's ``--arm serial`` and
the mocap's ``--source natnet`` run against it exactly as against the arm: commands travel the
serial protocol, the steppers move with the firmware's speed and acceleration limits, and the
tip comes back by UDP, sampled at the mocap's rate with the twin's measurement noise.

The tip is the twin's at the motors' physical positions, counted from where they stood when the
board first booted (an arm that was straight then): a later reboot zeroes the firmware's counters
but leaves the tendons where they are, as on the real board, so an arm left pulled stays pulled.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.hw.arduino import ACCEL_STEPS_S2, MAX_SPEED_STEPS_S
from shared.hw.firmware_twin import FirmwareTwin
from shared.hw.natnet_twin import NatNetTwin


class ArmStandIn:
    """Firmware twin, tendon twin and NatNet twin wired together; a context manager.

    Args:
        params: the arm (module, actuator, measurement noise).
        seed: seed of the measurement noise of the streamed tip.
        boot_s: the board's bootloader time after each open of its port, s.
        max_speed_steps_s, accel_steps_s2: the steppers' limits, steps/s and steps/s^2.
        natnet: keyword arguments of :class:`NatNetTwin` (native version, bitstream version and reply,
            rate, transport, ports, rigid body).

    ``port`` is the serial device to open, ``command_port`` the NatNet command port (once entered).
    """

    def __init__(self, params: ArmParams | None = None, seed: int | None = 0, boot_s: float = 1.5,
                 max_speed_steps_s: float = MAX_SPEED_STEPS_S, accel_steps_s2: float = ACCEL_STEPS_S2,
                 natnet: dict[str, Any] | None = None) -> None:
        self.arm = SimArm(params or ArmParams(), seed=seed)
        self.board = FirmwareTwin(boot_s, max_speed_steps_s, accel_steps_s2)
        self.mocap = NatNetTwin(self.tip_mm, **(natnet or {}))

    def tip_mm(self) -> np.ndarray:
        """(3,) the measured tip where the motors physically stand now, mm (called by the NatNet twin's
        thread alone)."""
        return self.arm.step(self.board.physical_positions()).tip_mm

    @property
    def port(self) -> str:
        """The firmware twin's serial device."""
        return self.board.port

    @property
    def command_port(self) -> int:
        """The NatNet twin's command port (UDP)."""
        return self.mocap.command_port

    def __enter__(self) -> ArmStandIn:
        self.board.__enter__()
        try:
            self.mocap.__enter__()
        except BaseException:
            self.board.close()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop streaming, then the board."""
        self.mocap.close()
        self.board.close()
