"""The serial bridge (:class:`shared.hw.serial_arm.SerialArm`) against the firmware twin on a real pty."""

from __future__ import annotations

import fcntl
import logging
import os
import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from shared.errors import InputError
from shared.hw.arduino import move_time
from shared.hw.firmware_twin import BANNER, FirmwareTwin
from shared.hw.serial_arm import SerialArm, SerialLinkError

SPEED, ACCEL = 2000.0, 20000.0  # fast steppers: a move of 400 steps takes 0.3 s
BOOT_S = 0.05


class FakeClock:
    """Time that moves only when told to (or slept), s."""

    def __init__(self) -> None:
        self.t = 0.0
        self.slept: list[float] = []

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.t += seconds


@pytest.fixture
def board() -> Iterator[FirmwareTwin]:
    with FirmwareTwin(boot_s=BOOT_S, max_speed_steps_s=SPEED, accel_steps_s2=ACCEL) as twin:
        yield twin


def open_arm(board: FirmwareTwin, **options: object) -> SerialArm:
    defaults = {"banner_timeout_s": 2.0, "echo_timeout_s": 1.0, "max_speed_steps_s": SPEED, "accel_steps_s2": ACCEL}
    return SerialArm(board.port, **{**defaults, **options})


def test_it_waits_for_the_banner_of_the_board_it_rebooted(board: FirmwareTwin) -> None:
    start = time.monotonic()
    with open_arm(board) as arm:
        assert time.monotonic() - start >= BOOT_S
        assert arm.banner == BANNER.decode() and board.boots == 1


def test_a_step_sends_the_rounded_target_and_returns_the_echoed_integers(board: FirmwareTwin) -> None:
    with open_arm(board) as arm:
        measured = arm.step(np.array([100.4, -200.6, 3.0]))
        assert measured.tip_mm is None and measured.fresh and measured.fk_branch is None
        assert measured.motor_steps.tolist() == [100.0, -201.0, 3.0]
        assert board.targets.tolist() == [100, -201, 3] and board.commands == 1
        with pytest.raises(InputError, match="motor_steps"):
            arm.step(np.array([np.nan, 0.0, 0.0]))
        assert board.commands == 1


def test_reset_homes_and_returns_when_the_move_is_done() -> None:
    clock = FakeClock()
    with FirmwareTwin(boot_s=BOOT_S, max_speed_steps_s=SPEED, accel_steps_s2=ACCEL, now=clock.now) as board, \
            open_arm(board, now=clock.now, sleep=clock.sleep) as arm:
        arm.step(np.array([400.0, -100.0, 0.0]))
        clock.t = 1.0  # long at rest there
        assert board.positions().tolist() == [400, -100, 0]
        measured = arm.reset(seed=3)
        assert measured.motor_steps.tolist() == [0, 0, 0] and board.targets.tolist() == [0, 0, 0]
        assert clock.slept == [pytest.approx(move_time(400, SPEED, ACCEL))]
        np.testing.assert_allclose(board.positions(), 0.0, atol=1e-9)
        clock.t -= 0.01
        assert board.positions()[0] > 0.1, "the move takes all of that wait"


@contextmanager
def fake_board_and_arm(clock: FakeClock) -> Iterator[tuple[FirmwareTwin, SerialArm]]:
    """The twin and the bridge on one fake clock."""
    with FirmwareTwin(boot_s=BOOT_S, max_speed_steps_s=SPEED, accel_steps_s2=ACCEL, now=clock.now) as board, \
            open_arm(board, now=clock.now, sleep=clock.sleep) as arm:
        yield board, arm


def test_reset_mid_move_waits_for_the_arm_to_turn_and_come_back() -> None:
    """At 0.1 s into a move of 1000 steps the motor is at 100 steps and at top speed (2000 steps/s):
    it brakes for 0.1 s (to 200 steps) and comes back in 0.2 s, so the reset waits 0.3 s, not the
    1.1 s of the two whole moves end to end (nor the 0.6 s of the first move's end)."""
    clock = FakeClock()
    with fake_board_and_arm(clock) as (board, arm):
        arm.step(np.array([0.0, 1000.0, 0.0]))
        assert arm.settled_at == pytest.approx(move_time(1000, SPEED, ACCEL))
        clock.t = 0.1
        np.testing.assert_allclose(board.positions(), [0.0, 100.0, 0.0])
        arm.reset()
        assert clock.slept == [pytest.approx(0.3)]
        np.testing.assert_allclose(board.positions(), 0.0, atol=1e-9)
        clock.t -= 0.01
        assert board.positions()[1] > 0.1, "the arm is still on its way back until the wait ends"


def test_a_command_mid_move_settles_when_the_steppers_do() -> None:
    """A second target on the way to the first: no wait of the first move is added to the second."""
    clock = FakeClock()
    with fake_board_and_arm(clock) as (board, arm):
        arm.step(np.array([400.0, 0.0, 0.0]))
        clock.t = 0.1  # at 100 steps and 2000 steps/s: it cruises 300 steps (0.15 s), brakes over 100 (0.1 s)
        arm.step(np.array([500.0, 0.0, 0.0]))
        assert arm.settled_at == pytest.approx(0.35)  # not 0.3 + 0.14 s (the old rule: the moves end to end)
        clock.t = 0.35
        np.testing.assert_allclose(board.positions(), [500.0, 0.0, 0.0])


@pytest.mark.parametrize(("home", "targets", "commands"), [(True, [0, 0, 0], 2), (False, [300, 0, -5], 1)])
def test_closing_homes_unless_told_not_to(board: FirmwareTwin, home: bool, targets, commands) -> None:
    with open_arm(board, home_on_close=home) as arm:
        arm.step(np.array([300.0, 0.0, -5.0]))
    assert board.wait_for(lambda b: not b.connected, 2)
    assert board.targets.tolist() == targets and board.commands == commands
    arm.close()  # once closed, again is nothing


def test_closing_waits_until_the_arm_should_be_home(caplog) -> None:
    clock = FakeClock()
    with caplog.at_level(logging.INFO, logger="shared.hw.serial_arm"), fake_board_and_arm(clock) as (board, arm):
        arm.step(np.array([400.0, -100.0, 0.0]))
        clock.t = 1.0  # long at rest there
        arm.close()
        assert clock.slept == [pytest.approx(move_time(400, SPEED, ACCEL))]  # 0.3 s
        assert f"{board.port}: homing on close, 0.30 s" in caplog.messages
        np.testing.assert_allclose(board.positions(), 0.0, atol=1e-9)
        clock.t -= 0.01
        assert board.positions()[0] > 0.1, "the move takes all of that wait"


def test_closing_waits_at_most_a_minute_for_a_move_that_slow_settings_would_stretch(caplog) -> None:
    from shared.hw.serial_arm import CLOSE_WAIT_MAX_S

    clock = FakeClock()
    with caplog.at_level(logging.INFO, logger="shared.hw.serial_arm"), \
            FirmwareTwin(boot_s=BOOT_S, now=clock.now) as board, \
            open_arm(board, now=clock.now, sleep=clock.sleep, max_speed_steps_s=5.0) as arm:  # 400 steps: 80 s
        arm.step(np.array([400.0, 0.0, 0.0]))
        clock.t += 100.0
        arm.close()
        assert clock.slept == [CLOSE_WAIT_MAX_S]
        assert "the homing move should take 80 s: waiting 60 s only" in caplog.text


def test_a_reopened_port_finds_the_board_rebooted_at_zero(board: FirmwareTwin) -> None:
    with open_arm(board, home_on_close=False) as arm:
        arm.step(np.array([300.0, 200.0, 100.0]))
    with open_arm(board) as arm:  # at once: the close and the open are seen as two events
        assert board.boots == 2 and board.commands == 0
        assert board.targets.tolist() == [0, 0, 0] and board.positions().tolist() == [0, 0, 0]
        assert arm.target.tolist() == [0, 0, 0]
        assert np.abs(board.physical_positions()).max() > 0, "the reboot stopped the arm on its way"


def test_many_quick_reopens_each_reboot_it(board: FirmwareTwin) -> None:
    for k in range(1, 6):
        with open_arm(board, home_on_close=False) as arm:
            arm.step(np.array([k, 0.0, 0.0]))
            assert board.boots == k and board.commands == 1


def test_no_banner_is_an_error_naming_the_port(board: FirmwareTwin) -> None:
    board.banner = None
    start = time.monotonic()
    with pytest.raises(SerialLinkError, match="no ready banner within 0.3 s") as caught:
        open_arm(board, banner_timeout_s=0.3)
    assert caught.value.port == board.port and board.port in str(caught.value)
    assert 0.3 <= time.monotonic() - start < 2.0
    assert board.wait_for(lambda b: not b.connected, 2), "the port is closed again"
    assert exclusive_flag(board.port) == 0  # and free for the next try


@pytest.mark.parametrize(("knob", "message"), [
    ("mute", r"sent b'1,2,3\+', no echo within 0.2 s \(received b''\)"),
    ("wrong_echo", r"sent b'1,2,3\+', received the echo b'2,2,3\\r\\n'"),
])
def test_a_missing_or_wrong_echo_is_an_error_and_the_link_is_given_up(board: FirmwareTwin, knob, message) -> None:
    with open_arm(board, echo_timeout_s=0.2) as arm:
        setattr(board, knob, True)
        with pytest.raises(SerialLinkError, match=message) as caught:
            arm.step(np.array([1.0, 2.0, 3.0]))
        assert board.port in str(caught.value) and arm.broken
        with pytest.raises(SerialLinkError, match="link lost before"):
            arm.step(np.array([1.0, 2.0, 3.0]))
        start = time.monotonic()
    assert time.monotonic() - start < 0.2, "the home is sent, not awaited"
    assert board.wait_for(lambda b: not b.connected, 2)
    assert board.commands == 2 and board.targets.tolist() == [0, 0, 0], "the home of close, best effort"


def test_a_broken_link_is_not_homed_unless_closing_homes(board: FirmwareTwin) -> None:
    with open_arm(board, echo_timeout_s=0.2, home_on_close=False) as arm:
        board.mute = True
        with pytest.raises(SerialLinkError):
            arm.step(np.array([1.0, 2.0, 3.0]))
    assert board.wait_for(lambda b: not b.connected, 2)
    assert board.commands == 1


def test_a_line_that_is_no_echo_is_an_error_naming_it(board: FirmwareTwin) -> None:
    with open_arm(board) as arm:
        arm._serial.write(b"x+")  # the board answers garbage with a line of its own, which is then taken
        with pytest.raises(SerialLinkError, match=r"sent b'1,2,3\+', received b'\? x\\r\\n': not an echo"):
            arm.step(np.array([1.0, 2.0, 3.0]))


def test_a_port_that_goes_away_is_a_lost_link_and_closing_writes_nothing(board: FirmwareTwin, caplog) -> None:
    with caplog.at_level(logging.INFO, logger="shared.hw.serial_arm"), open_arm(board) as arm:
        board.close()
        with pytest.raises(SerialLinkError, match="link lost") as caught:
            arm.step(np.array([1.0, 2.0, 3.0]))
        assert board.port in str(caught.value) and arm.port_lost
    assert "the port failed; the arm is left where it is" in caplog.text
    assert "sent the arm home" not in caplog.text


TIOCGEXCL = 0x80045440  # Linux: read the tty's exclusive flag (an int, 1 when set); termios lacks it


def exclusive_flag(port: str) -> int:
    fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        return struct.unpack("i", fcntl.ioctl(fd, TIOCGEXCL, struct.pack("i", 0)))[0]
    finally:
        os.close(fd)


def test_the_port_is_held_exclusively_while_open(board: FirmwareTwin) -> None:
    # Tests run as root, whom TIOCEXCL does not stop: a second open would succeed here. So the
    # test reads the flag through a second fd (each open reboots the twin, which does not matter).
    with open_arm(board, home_on_close=False):
        assert exclusive_flag(board.port) == 1
    assert exclusive_flag(board.port) == 0, "the flag goes with the bridge"


def test_boot_lines_after_the_banner_are_drained_before_the_first_command(caplog) -> None:
    lines = (b"shield 0x60 ok", b"shield 0x61 ok")
    with FirmwareTwin(boot_s=BOOT_S, max_speed_steps_s=SPEED, accel_steps_s2=ACCEL,
                      extra_boot_lines=lines) as board, \
            caplog.at_level(logging.DEBUG, logger="shared.hw.serial_arm"), open_arm(board) as arm:
        assert arm.banner == BANNER.decode()
        assert arm.step(np.array([1.0, 2.0, 3.0])).motor_steps.tolist() == [1, 2, 3]
    drained = [m for m in caplog.messages if "drained" in m]
    assert drained == [f"{board.port}: after the banner, drained {line!r}" for line in (raw + b"\r\n" for raw in lines)]


def test_a_port_that_does_not_open_is_named(board: FirmwareTwin, tmp_path) -> None:
    missing = str(tmp_path / "ttyACM9")
    with pytest.raises(SerialLinkError, match="cannot open") as caught:
        SerialArm(missing)
    assert caught.value.port == missing
    with open_arm(board), pytest.raises(SerialLinkError, match="cannot open"):
        open_arm(board)  # one bridge per port


def test_behind_the_plant_host_states_carry_the_echoed_steps_and_no_tip(board: FirmwareTwin) -> None:
    from shared.arm.params import Actuator
    from shared.messages import ArmCommand, ResetRequest
    from shared.plant_host import PlantHost

    sent = []
    with open_arm(board) as arm:
        plant = PlantHost(arm, Actuator(), "wallclock", sent.append)
        plant.reset(ResetRequest(episode=4))
        assert plant.apply(ArmCommand(episode=4, step=0, motor_steps=(10.6, -3.2, 0.0)))
        plant.hold(0.0)  # the held target is sent again
        assert not plant.apply(ArmCommand(episode=4, step=1, motor_steps=(4000.0, 0.0, 0.0)))  # out of range
        assert [(s.step, s.motor_steps, s.sim_tip_mm, s.fk_branch) for s in sent] == [
            (-1, (0.0, 0.0, 0.0), None, None), (0, (11.0, -3.0, 0.0), None, None), (0, (11.0, -3.0, 0.0), None, None)]
        assert board.commands == 3 and board.targets.tolist() == [11, -3, 0]


def test_a_device_that_never_stops_printing_after_its_banner_is_refused() -> None:
    """Not the firmware (a logger, a GPS on the wrong port): the drain after the banner gives up."""
    import threading
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def chatter() -> None:
        while not stop.wait(0.02):
            os.write(master, BANNER + b"\r\n")

    talker = threading.Thread(target=chatter)
    talker.start()
    try:
        start = time.monotonic()
        with pytest.raises(SerialLinkError, match=r"still prints 0.5 s after its banner"):
            SerialArm(os.ttyname(slave), banner_timeout_s=0.5)
        assert time.monotonic() - start < 3.0
    finally:
        stop.set()
        talker.join()
        os.close(slave)
        os.close(master)
