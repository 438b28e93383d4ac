"""The Arduino firmware's serial protocol and its steppers' motion, as pure functions (no I/O).

The board takes absolute stepper targets as ASCII ``"a,b,c"`` terminated by ``'+'`` (integers,
steps) and echoes each command back on a line; on boot it prints a ready banner. Its AccelStepper
motors move towards the targets with a trapezoidal speed profile (a triangle when the move is too
short to reach the top speed), and report no positions: the host knows when a move is done only
from the profile's duration, :func:`move_time`.
"""

from __future__ import annotations

import math
import re

import numpy as np

from shared.errors import EtdeepcError, InputError
from shared.validate import finite_array

TERMINATOR = b"+"  # ends a command; the firmware acts on it
MAX_SPEED_STEPS_S = 100.0  # the firmware's AccelStepper setMaxSpeed, steps/s
ACCEL_STEPS_S2 = 500.0  # the firmware's AccelStepper setAcceleration, steps/s^2
FIRMWARE_STEPS_PER_REV = 200  # the authors' steppers (DOUBLE stepping), which those two limits count in
_ECHO = re.compile(r"\s*([+-]?\d+)\s*,\s*([+-]?\d+)\s*,\s*([+-]?\d+)\s*\+?\s*")


class EchoFormatError(EtdeepcError):
    """A line from the board that is not three integers.

    Attributes:
        line: the line as received (bytes, undecoded).
    """

    def __init__(self, line: bytes) -> None:
        super().__init__(f"not an echo of three integers: {line!r}")
        self.line = line


def round_target(target: object, field: str = "target") -> tuple[int, int, int]:
    """The integer targets the board will be sent for ``target``.

    Args:
        target: (3,) absolute stepper targets, steps (floats are rounded half to even).
        field: named in the error.

    Raises:
        InputError: not a 3-vector, or a value that is not finite.
    """
    arr = finite_array(target, field, (3,))
    a, b, c = (int(v) for v in np.rint(arr))
    return a, b, c


def encode_target(target: object, field: str = "target") -> bytes:
    """The command bytes for ``target`` (3,) steps: ``b"a,b,c+"`` with the values rounded.

    Raises:
        InputError: as :func:`round_target`.
    """
    return ",".join(str(v) for v in round_target(target, field)).encode("ascii") + TERMINATOR


def parse_echo(line: bytes) -> tuple[int, int, int]:
    """The three integers of an echo line (spaces, a trailing ``'+'`` and CR/LF are allowed).

    Raises:
        EchoFormatError: the line is not three integers (it names the line).
    """
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise EchoFormatError(line) from None
    match = _ECHO.fullmatch(text)
    if match is None:
        raise EchoFormatError(line)
    a, b, c = (int(v) for v in match.groups())
    return a, b, c


def move_time(distance_steps: float, max_speed_steps_s: float = MAX_SPEED_STEPS_S,
              accel_steps_s2: float = ACCEL_STEPS_S2) -> float:
    """Duration (s) of a move from rest to rest over ``distance_steps`` (its sign does not matter).

    Accelerate at ``accel_steps_s2`` up to ``max_speed_steps_s``, cruise, decelerate: a trapezoid
    taking d/v + v/a when d >= v^2/a, else a triangle taking 2 sqrt(d/a).

    Raises:
        InputError: a speed or acceleration that is not positive, or a distance that is not finite.
    """
    if not math.isfinite(distance_steps):
        raise InputError("distance_steps", f"not finite: {distance_steps}")
    if not max_speed_steps_s > 0:
        raise InputError("max_speed_steps_s", f"must be positive, got {max_speed_steps_s}")
    if not accel_steps_s2 > 0:
        raise InputError("accel_steps_s2", f"must be positive, got {accel_steps_s2}")
    distance = abs(distance_steps)
    if distance >= max_speed_steps_s**2 / accel_steps_s2:
        return distance / max_speed_steps_s + max_speed_steps_s / accel_steps_s2
    return 2.0 * math.sqrt(distance / accel_steps_s2)
