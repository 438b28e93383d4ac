"""The Arduino firmware's twin on a pseudo-terminal, for tests and for a lab without the arm.

``with FirmwareTwin() as board:`` opens a pty pair and serves the board's side in a thread;
``board.port`` is the device path a ``serial.Serial`` (or :class:`shared.hw.serial_arm.SerialArm`)
opens. Like the AVR board, it reboots on every open of the port: the motors stop where they are and
their step counters and targets go to 0 (:meth:`FirmwareTwin.positions` counts from there, and
:meth:`FirmwareTwin.physical_positions` from where they stood at the first boot), input is lost
for ``boot_s`` (the bootloader), then the banner line is printed (and any further boot lines). Commands
``"a,b,c+"`` are echoed on a line and set the targets of three steppers that move with
AccelStepper-like limits (:mod:`shared.hw.stepper_motion`).

Opens are seen through inotify on the slave's device node (Linux): every open and close of the
path is a queued event, so a close followed at once by an open is still two. (``poll`` on the
master reports POLLHUP while no process has the slave open, but only as a level: a reopen that
comes before the thread polls again goes unseen.) The twin keeps no slave fd of its own.
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
import tty
from collections.abc import Callable

import numpy as np

from shared.hw.arduino import ACCEL_STEPS_S2, MAX_SPEED_STEPS_S, TERMINATOR
from shared.hw.open_watch import IN_CLOSE, IN_OPEN, OpenWatch
from shared.hw.stepper_motion import Stepper

log = logging.getLogger(__name__)

BANNER = b"etdeepc firmware twin ready"


class FirmwareTwin:
    """The board behind a pty; a context manager (the thread is joined and the fds closed on exit).

    Args:
        boot_s: bootloader time after an open before the banner, s (input meanwhile is lost).
        max_speed_steps_s: stepper top speed, steps/s; accel_steps_s2: stepper acceleration, steps/s^2.
        banner: the ready line (without its CR/LF); None boots silently (a fault to emulate).
        extra_boot_lines: lines printed after the banner (without their CR/LF), as a firmware that
            says more on boot does.
        mute: take commands without echoing them (a fault).
        wrong_echo: echo each command with its first value off by one (a fault).
        now: the time source of the motion, s.

    The three fault knobs may be changed while it runs.
    """

    def __init__(self, boot_s: float = 1.5, max_speed_steps_s: float = MAX_SPEED_STEPS_S,
                 accel_steps_s2: float = ACCEL_STEPS_S2, banner: bytes | None = BANNER,
                 extra_boot_lines: tuple[bytes, ...] = (), mute: bool = False, wrong_echo: bool = False,
                 now: Callable[[], float] = time.monotonic) -> None:
        self.boot_s, self.banner, self.mute, self.wrong_echo, self.now = boot_s, banner, mute, wrong_echo, now
        self.extra_boot_lines = extra_boot_lines
        self._steppers = [Stepper(max_speed_steps_s, accel_steps_s2) for _ in range(3)]
        self._offsets = np.zeros(3)  # where each motor's counter 0 is, from its position at the first boot, steps
        self._changed = threading.Condition()
        self._stop = threading.Event()
        self._connected = False
        self.boots = 0  # opens of the port seen (each a reboot)
        self.commands = 0  # commands taken since the last boot
        self._master: int | None = None
        self._wake: tuple[int, int] | None = None
        self._watch: OpenWatch | None = None
        self._thread: threading.Thread | None = None
        self.port = ""

    def __enter__(self) -> FirmwareTwin:
        self._master, slave = os.openpty()
        try:
            self.port = os.ttyname(slave)
            tty.setraw(slave)  # no echo or line editing by the pty itself, whoever opens it
        finally:
            os.close(slave)
        os.set_blocking(self._master, False)  # a host that reads nothing fills the pty: drop, as a UART would
        try:
            self._watch = OpenWatch(self.port)
        except BaseException:
            os.close(self._master)
            raise
        self._wake = os.pipe()
        self._thread = threading.Thread(target=self._serve, daemon=True, name=f"firmware twin {self.port}")
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the thread and close the pty (an open port then reads end of file)."""
        if self._thread is not None:
            self._stop.set()
            os.write(self._wake[1], b"x")
            self._thread.join()
            self._thread = None
        for fd in (self._master, *(self._wake or ())):
            if fd is not None:
                os.close(fd)
        if self._watch is not None:
            self._watch.close()
        self._master, self._wake, self._watch = None, None, None

    @property
    def connected(self) -> bool:
        """True while a process has the port open."""
        return self._connected

    @property
    def targets(self) -> np.ndarray:
        """(3,) the steppers' targets, steps."""
        with self._changed:
            return np.array([s.target for s in self._steppers])

    def positions(self) -> np.ndarray:
        """(3,) the steppers' positions now as the firmware counts them (from 0 at its last boot), steps
        (float: the motion is continuous)."""
        with self._changed:
            t = self.now()
            return np.array([s.state(t)[0] for s in self._steppers])

    def physical_positions(self) -> np.ndarray:
        """(3,) where the motors physically are now, from where they stood at the first boot, steps: a
        reboot zeroes the counters, not the arm."""
        with self._changed:
            t = self.now()
            return np.array([s.state(t)[0] for s in self._steppers]) + self._offsets

    def wait_for(self, condition: Callable[[FirmwareTwin], bool], timeout_s: float) -> bool:
        """Wait until ``condition(self)`` holds after a change of connection, boot or command; False on timeout.
        Motion wakes no one: wait for it with :meth:`wait_until_at_rest`."""
        with self._changed:
            return self._changed.wait_for(lambda: condition(self), timeout_s)

    def wait_until_at_rest(self, timeout_s: float) -> bool:
        """Wait until every stepper is at rest on its target (re-planned if a command comes meanwhile);
        False if one is still moving after ``timeout_s`` (s, wall time).

        The motion's end is computed on the twin's clock (``now``), so that clock must run in seconds
        of wall time (a fake clock that stands still runs to the timeout, unless already at rest).
        """
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                remaining = max(s.rest_at() for s in self._steppers) - self.now()
                if remaining <= 0:
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(remaining, left))

    def _serve(self) -> None:
        poller = select.poll()
        poller.register(self._watch.fd, select.POLLIN)
        poller.register(self._wake[0], select.POLLIN)
        opens, pending = 0, b""
        banner_due: float | None = None  # while booting
        while not self._stop.is_set():
            timeout = None if banner_due is None else max(0.0, banner_due - time.monotonic())
            events = dict(poller.poll(None if timeout is None else 1000.0 * timeout))
            for mask in self._watch.events() if self._watch.fd in events else ():
                if mask & IN_OPEN:
                    if opens == 0:
                        poller.register(self._master, select.POLLIN)
                    opens += 1
                    self._reboot()
                    banner_due, pending = time.monotonic() + self.boot_s, b""
                elif mask & IN_CLOSE and opens > 0:
                    opens -= 1
                    if opens == 0:  # the master would report POLLHUP, at once, on every poll
                        if banner_due is None:  # what was written before the close still arrives
                            pending = self._take(pending + self._read())
                        poller.unregister(self._master)
                        self._set_connected(False)
                        banner_due = None
            if opens and events.get(self._master, 0) & select.POLLIN:
                data = self._read()
                if banner_due is None:  # the bootloader drops what comes before the banner
                    pending = self._take(pending + data)
            if banner_due is not None and time.monotonic() >= banner_due:
                banner_due = None
                if self.banner is not None:
                    self._write(b"".join(line + b"\r\n" for line in (self.banner, *self.extra_boot_lines)))

    def _set_connected(self, connected: bool) -> None:
        with self._changed:
            if self._connected != connected:
                self._connected = connected
                self._changed.notify_all()

    def _reboot(self) -> None:
        with self._changed:
            t = self.now()
            for k, stepper in enumerate(self._steppers):  # the motors stop where they are; the counters go to 0
                self._offsets[k] += stepper.state(t)[0]
                stepper.zero()
            self._connected, self.commands = True, 0
            self.boots += 1
            self._changed.notify_all()
        log.info("%s opened: rebooting (boot %d)", self.port, self.boots)

    def _read(self) -> bytes:
        try:
            return os.read(self._master, 4096)
        except OSError:  # the slave closed between poll and read: the next poll says so
            return b""

    def _write(self, data: bytes) -> None:
        try:
            os.write(self._master, data)
        except OSError as exc:  # the pty is full (nobody reads) or the port closed meanwhile
            log.debug("firmware twin could not write %r: %s", data, exc)

    def _take(self, data: bytes) -> bytes:
        """Act on every complete command in ``data``; returns the unfinished rest."""
        *commands, rest = data.split(TERMINATOR)
        for raw in commands:
            self._command(raw.strip())
        return rest

    def _command(self, text: bytes) -> None:
        try:
            values = [int(v) for v in text.split(b",")]
            if len(values) != 3:
                raise ValueError(text)
        except ValueError:
            log.warning("firmware twin: not a command: %r", text)
            self._write(b"? " + text + b"\r\n")
            return
        with self._changed:
            t = self.now()
            for stepper, value in zip(self._steppers, values, strict=True):
                stepper.move_to(value, t)
            self.commands += 1
            self._changed.notify_all()
        log.debug("command %d: %s", self.commands, values)
        if not self.mute:
            echoed = [values[0] + 1, *values[1:]] if self.wrong_echo else values
            self._write(",".join(str(v) for v in echoed).encode("ascii") + b"\r\n")
