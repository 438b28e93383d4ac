"""The real arm through its Arduino: a :class:`shared.arm.plant.Plant` over pyserial.

Opening the port reboots the board; the arm is ready once its banner line arrives and the board
has gone quiet (whatever else it prints on boot is drained). The port is held exclusively
(``TIOCEXCL``): a serial monitor opened meanwhile would reboot the board under the arm. Each
command is written as an absolute target (:func:`shared.hw.arduino.encode_target`) and the call
returns once the board has echoed it: the steppers are then on their way, and the echoed integers
are the motor positions applied. The board reports no positions and the arm measures no tip (the
mocap does), so a measurement carries only the applied steps. The bridge follows each motor with
the firmware's own motion model (:class:`shared.hw.stepper_motion.Stepper`, re-planned on every
echo), so the homing of :meth:`SerialArm.reset` and of :meth:`SerialArm.close` returns when the
arm should be at rest at home.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import termios
import time
from collections.abc import Callable

import numpy as np
import serial

from shared.arm.plant import TipMeasurement
from shared.errors import EtdeepcError
from shared.hw.arduino import (
    ACCEL_STEPS_S2,
    MAX_SPEED_STEPS_S,
    EchoFormatError,
    encode_target,
    parse_echo,
    round_target,
)
from shared.hw.stepper_motion import Stepper

log = logging.getLogger(__name__)

HOME = np.zeros(3)
CLOSE_WAIT_MAX_S = 60.0  # a stop waits at most this long for the homing move (a full-range one takes 32 s at the
# firmware's 100 steps/s); the board finishes it on its own, so only a mistyped speed setting would reach it
QUIET_S = 0.1  # after the banner the board is ready once it has printed nothing for this long, s (a
# firmware may print more boot lines; at 1 Mbaud a line takes well under a millisecond)


class SerialLinkError(EtdeepcError):
    """The board does not answer as the firmware does: no banner, no echo, a wrong echo, a lost port.

    Attributes:
        port: the serial device.
    """

    def __init__(self, port: str, message: str) -> None:
        super().__init__(f"serial port {port}: {message}")
        self.port = port


class SerialArm:
    """The arm behind the Arduino firmware on ``port``; a context manager (closing homes it).

    Args:
        port: serial device, e.g. /dev/ttyACM0.
        baud_rate: the firmware's serial speed, baud.
        banner_timeout_s: how long to wait for the ready line after opening (the board reboots), s.
        echo_timeout_s: how long to wait for the echo of a command, s.
        max_speed_steps_s, accel_steps_s2: the firmware's stepper limits, steps/s and steps/s^2
            (they time the homing move).
        home_on_close: :meth:`close` sends the arm home first, and waits until it should be there.
        now, sleep: time source and sleep, s.

    Raises:
        SerialLinkError: the port does not open, or no banner comes.
    """

    def __init__(self, port: str, baud_rate: int = 1_000_000, banner_timeout_s: float = 5.0,
                 echo_timeout_s: float = 0.5, max_speed_steps_s: float = MAX_SPEED_STEPS_S,
                 accel_steps_s2: float = ACCEL_STEPS_S2, home_on_close: bool = True,
                 now: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> None:
        self.port, self.echo_timeout_s, self.home_on_close = port, echo_timeout_s, home_on_close
        self.max_speed_steps_s, self.accel_steps_s2 = max_speed_steps_s, accel_steps_s2
        self.now, self.sleep = now, sleep
        self.target = HOME.copy()  # the last target echoed (the board's are 0 after its reboot)
        # the motors as the firmware moves them, from 0 at rest (its counters after the reboot)
        self.steppers = [Stepper(max_speed_steps_s, accel_steps_s2) for _ in range(3)]
        self.settled_at = now()  # when the arm should be at rest on the target, s
        self.broken = False  # a link error happened: no more commands
        self.port_lost = False  # the port itself failed (unplugged): nothing more is written to it
        try:
            self._serial = serial.Serial(port, baud_rate, timeout=banner_timeout_s, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SerialLinkError(port, f"cannot open ({exc})") from None
        try:
            self._lock_port()
            self.banner = self._banner(banner_timeout_s, baud_rate)
            self._drain(banner_timeout_s)
        except BaseException:
            self._unlock_port()
            self._serial.close()
            raise
        log.info("%s: board ready (%s)", port, self.banner)

    def __enter__(self) -> SerialArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def reset(self, seed: int | None = None) -> TipMeasurement:
        """Home (0, 0, 0) and return once the arm should be there; ``seed`` is unused (no noise to seed).

        Raises:
            SerialLinkError: no echo, a wrong one, or a lost port.
        """
        measured = self.step(HOME)
        wait = self.settled_at - self.now()
        if wait > 0:
            log.debug("%s: homing, %.2f s", self.port, wait)
            self.sleep(wait)
        return measured

    def step(self, steps: np.ndarray) -> TipMeasurement:
        """Send the absolute target ``steps`` (3,) (rounded) and return once the board has echoed it.

        Returns:
            No tip (the mocap measures it); ``motor_steps`` are the echoed integers.
        Raises:
            InputError: not a finite 3-vector.
            SerialLinkError: no echo within ``echo_timeout_s``, a wrong one, or a lost port.
        """
        sent = round_target(steps, "motor_steps")
        command = encode_target(sent)
        if self.broken:
            raise SerialLinkError(self.port, f"link lost before; not sending {command!r}")
        try:
            echoed = self._send(command, sent)
        except SerialLinkError:
            self.broken = True
            raise
        applied = np.array(echoed, dtype=float)
        t = self.now()  # the board re-plans from wherever its motors are when the command arrives
        for stepper, value in zip(self.steppers, applied, strict=True):
            stepper.move_to(value, t)
        self.settled_at = max(stepper.rest_at() for stepper in self.steppers)
        self.target = applied
        return TipMeasurement(tip_mm=None, fresh=True, fk_branch=None, motor_steps=applied)

    def close(self, home: bool | None = None) -> None:
        """Home the arm (``home``, default ``home_on_close``), wait until it should be there, and close
        the port (an open right after would reboot the board mid-move, and its pose would become the
        board's zero).

        After a link error (no echo, a wrong one) the home is sent once more, best effort: no echo
        awaited, no wait for the move. Once the port itself has failed nothing is written.
        """
        if not self._serial.is_open:
            return
        try:
            if self.home_on_close if home is None else home:
                self._home_before_closing()
        finally:
            self._unlock_port()
            self._serial.close()

    def _home_before_closing(self) -> None:
        if self.port_lost:
            log.error("%s: the port failed; the arm is left where it is", self.port)
        elif self.broken:
            try:
                self._serial.write(encode_target(HOME))
                log.warning("%s: after the link error, sent the arm home without awaiting the echo; if the board "
                            "rebooted, its zero is where the arm stopped: see the arm is straight before restarting",
                            self.port)
            except (serial.SerialException, OSError) as exc:
                log.error("%s: could not send the arm home after the link error (%s)", self.port, exc)
        else:
            try:
                self.step(HOME)
            except SerialLinkError as exc:
                log.error("%s", exc)
                return
            wait = self.settled_at - self.now()  # the homing move's own time, at most
            log.info("%s: homing on close, %.2f s", self.port, max(wait, 0.0))
            if wait > CLOSE_WAIT_MAX_S:
                log.warning("%s: the homing move should take %.0f s: waiting %g s only (the board finishes it on "
                            "its own; are the stepper speed settings right?)", self.port, wait, CLOSE_WAIT_MAX_S)
                wait = CLOSE_WAIT_MAX_S
            if wait > 0:
                self.sleep(wait)

    def _send(self, command: bytes, sent: tuple[int, int, int]) -> tuple[int, int, int]:
        try:
            self._serial.write(command)
        except (serial.SerialException, OSError) as exc:
            self.port_lost = True
            raise SerialLinkError(self.port, f"link lost writing {command!r} ({exc})") from None
        deadline = self.now() + self.echo_timeout_s
        while True:
            line = self._line(deadline)
            if not line.endswith(b"\n"):
                raise SerialLinkError(self.port, f"sent {command!r}, no echo within {self.echo_timeout_s:g} s "
                                                 f"(received {line!r})")
            if not line.strip():
                continue
            try:
                echoed = parse_echo(line)
            except EchoFormatError:
                raise SerialLinkError(self.port, f"sent {command!r}, received {line!r}: not an echo") from None
            if echoed != sent:
                raise SerialLinkError(self.port, f"sent {command!r}, received the echo {line!r}")
            return echoed

    def _banner(self, timeout_s: float, baud_rate: int) -> str:
        deadline = self.now() + timeout_s
        while True:
            line = self._line(deadline)
            if not line.endswith(b"\n"):
                raise SerialLinkError(self.port, f"no ready banner within {timeout_s:g} s of opening (received "
                                                 f"{line!r}); is the firmware flashed, at {baud_rate} baud?")
            if line.strip():
                return line.strip().decode("ascii", "replace")

    def _drain(self, timeout_s: float) -> None:
        """Read what the board prints after its banner until it is quiet for ``QUIET_S``.

        Raises:
            SerialLinkError: it is still printing ``timeout_s`` after the banner.
        """
        deadline = self.now() + timeout_s
        while True:
            self._serial.timeout = QUIET_S
            try:
                data = self._serial.readline()
            except (serial.SerialException, OSError) as exc:
                raise SerialLinkError(self.port, f"link lost after the banner ({exc})") from None
            if not data:
                return
            log.debug("%s: after the banner, drained %r", self.port, data)
            if self.now() > deadline:
                raise SerialLinkError(self.port, f"the board still prints {timeout_s:g} s after its banner "
                                                 f"(last {data!r}); not the firmware?")

    def _lock_port(self) -> None:
        """Make the port exclusive to this process: other opens (but root's) fail with EBUSY.

        pyserial's ``exclusive`` takes an advisory flock only, which a serial monitor ignores.
        """
        try:
            fcntl.ioctl(self._serial.fileno(), termios.TIOCEXCL)
        except OSError as exc:
            raise SerialLinkError(self.port, f"cannot make the port exclusive ({exc})") from None

    def _unlock_port(self) -> None:
        # the flag may outlive this fd (a pty whose master stays open keeps its tty): clear it
        with contextlib.suppress(OSError, ValueError, serial.SerialException):
            fcntl.ioctl(self._serial.fileno(), termios.TIOCNXCL)

    def _line(self, deadline: float) -> bytes:
        """One line (ending in LF), or what came before ``deadline`` (without one)."""
        self._serial.timeout = max(0.0, deadline - self.now())
        try:
            return self._serial.readline()
        except (serial.SerialException, OSError) as exc:
            self.port_lost = True
            raise SerialLinkError(self.port, f"link lost ({exc})") from None
