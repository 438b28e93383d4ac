"""The firmware twin on a real pseudo-terminal, spoken to with plain pyserial: boot, echo, reboot, motion."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator

import numpy as np
import pytest
import serial

from shared.hw.arduino import move_time
from shared.hw.firmware_twin import BANNER, FirmwareTwin

SPEED, ACCEL = 2000.0, 20000.0  # fast steppers: every move of these tests is over within a second


class FakeClock:
    """Time that moves only when told to, s."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def board(clock: FakeClock) -> Iterator[FirmwareTwin]:
    with FirmwareTwin(boot_s=0.05, max_speed_steps_s=SPEED, accel_steps_s2=ACCEL, now=clock.now) as twin:
        yield twin


def open_port(board: FirmwareTwin) -> serial.Serial:
    port = serial.Serial(board.port, 1_000_000, timeout=2.0)
    assert port.readline() == BANNER + b"\r\n"
    return port


def send(port: serial.Serial, command: bytes) -> bytes:
    port.write(command)
    return port.readline()


def test_each_open_reboots_it_and_the_banner_follows_the_boot(board: FirmwareTwin) -> None:
    assert board.wait_for(lambda b: b.boots == 0 and not b.connected, 1)
    with serial.Serial(board.port, 1_000_000, timeout=2.0) as port:
        port.write(b"100,0,0+")  # during the bootloader: lost
        assert port.readline() == BANNER + b"\r\n"
        assert board.boots == 1 and board.connected and board.commands == 0
        assert send(port, b"5,6,7+") == b"5,6,7\r\n"
        assert board.targets.tolist() == [5, 6, 7] and board.commands == 1
    assert board.wait_for(lambda b: not b.connected, 1)
    with serial.Serial(board.port, 1_000_000, timeout=2.0) as port:
        assert port.readline() == BANNER + b"\r\n"
        assert board.boots == 2 and board.commands == 0
        assert board.targets.tolist() == [0, 0, 0] and board.positions().tolist() == [0, 0, 0]


def test_commands_split_anywhere_are_taken_whole_and_garbage_is_answered_not_applied(board: FirmwareTwin) -> None:
    with open_port(board) as port:
        port.write(b"1,2")
        port.flush()
        assert send(port, b",3+\r\n4,5,6+") == b"1,2,3\r\n"
        assert port.readline() == b"4,5,6\r\n"
        assert send(port, b"\r\n7,8+") == b"? 7,8\r\n"
        assert board.targets.tolist() == [4, 5, 6] and board.commands == 2


def test_the_fault_knobs(board: FirmwareTwin) -> None:
    with open_port(board) as port:
        board.wrong_echo = True
        assert send(port, b"10,20,30+") == b"11,20,30\r\n"
        board.wrong_echo, board.mute = False, True
        port.timeout = 0.2
        assert send(port, b"40,50,60+") == b""
        assert board.wait_for(lambda b: b.commands == 2, 1) and board.targets.tolist() == [40, 50, 60]
    board.banner = None
    with serial.Serial(board.port, 1_000_000, timeout=0.3) as port:
        assert board.wait_for(lambda b: b.boots == 2, 1)
        assert port.readline() == b""


def test_motion_obeys_the_speed_and_acceleration_limits(board: FirmwareTwin, clock: FakeClock) -> None:
    """Targets sent while the steppers move (one of them reversing); positions sampled every ms."""
    dt = 1e-3
    samples = []
    with open_port(board) as port:
        plan = {0.0: b"600,-300,50+", 0.2: b"-200,-300,400+", 0.35: b"-200,100,400+"}
        for k in range(int(1.5 / dt)):
            clock.t = k * dt
            if (command := plan.get(round(clock.t, 6))) is not None:
                assert send(port, command) == command[:-1] + b"\r\n"
            samples.append(board.positions())
    positions = np.array(samples)
    speed = np.diff(positions, axis=0) / dt
    assert np.abs(speed).max() <= SPEED * (1 + 1e-9)
    assert np.abs(speed).max() > 0.99 * SPEED, "the steppers reach their top speed"
    assert np.abs(np.diff(speed, axis=0) / dt).max() <= ACCEL * (1 + 1e-6)
    np.testing.assert_array_equal(positions[-1], [-200, 100, 400])
    assert positions[:, 0].max() > 300, "the first stepper was on its way to 600 when it turned"


def test_a_move_from_rest_lasts_the_profiles_time(board: FirmwareTwin, clock: FakeClock) -> None:
    with open_port(board) as port:
        assert send(port, b"0,-1000,30+") == b"0,-1000,30\r\n"
        clock.t = move_time(1000, SPEED, ACCEL) - 1e-3
        assert board.positions()[1] > -1000 + 1e-6 and board.positions()[2] == 30
        clock.t += 1e-3
        assert board.positions().tolist() == [0, -1000, 30]


def test_a_reopen_mid_move_zeroes_the_counters_not_the_arm(board: FirmwareTwin, clock: FakeClock) -> None:
    with open_port(board) as port:
        assert send(port, b"1000,-1000,0+") == b"1000,-1000,0\r\n"
        clock.t = 0.1  # 100 steps out, at top speed
    assert board.wait_for(lambda b: not b.connected, 1)
    with open_port(board):
        assert board.boots == 2
        assert board.positions().tolist() == [0, 0, 0] and board.targets.tolist() == [0, 0, 0]
        np.testing.assert_allclose(board.physical_positions(), [100.0, -100.0, 0.0])
        clock.t = 5.0
        np.testing.assert_allclose(board.physical_positions(), [100.0, -100.0, 0.0], err_msg="stopped there")


def test_the_banner_may_be_followed_by_more_boot_lines(clock: FakeClock) -> None:
    with FirmwareTwin(boot_s=0.05, extra_boot_lines=(b"shield 0x60 ok", b"shield 0x61 ok"), now=clock.now) as board, \
            open_port(board) as port:
        assert port.readline() == b"shield 0x60 ok\r\n" and port.readline() == b"shield 0x61 ok\r\n"
        assert send(port, b"1,2,3+") == b"1,2,3\r\n"


def test_waiting_until_at_rest_ends_with_the_motion() -> None:
    with FirmwareTwin(boot_s=0.05, max_speed_steps_s=SPEED, accel_steps_s2=ACCEL) as board, \
            open_port(board) as port:
        assert board.wait_until_at_rest(0.0), "at rest before any command"
        assert send(port, b"0,600,0+") == b"0,600,0\r\n"
        assert not board.wait_until_at_rest(0.05)
        start = time.monotonic()
        assert board.wait_until_at_rest(2.0)
        assert time.monotonic() - start < move_time(600, SPEED, ACCEL), "not the timeout"
        assert board.positions().tolist() == [0, 600, 0]


def test_closing_joins_the_thread_and_closes_its_fds() -> None:
    before = set(os.listdir("/proc/self/fd"))
    twin = FirmwareTwin(boot_s=0.01)
    with twin:
        assert twin._thread.is_alive()
        thread = twin._thread
    assert not thread.is_alive()
    assert set(os.listdir("/proc/self/fd")) <= before


def test_a_host_that_reads_nothing_does_not_block_it(board: FirmwareTwin) -> None:
    with open_port(board) as port:
        port.write_timeout = 2.0  # a blocked twin would block this side too
        for k in range(3000):  # some 30 kB of echoes nobody reads: more than the pty holds
            port.write(b"%d,0,0+" % k)
        assert board.wait_for(lambda b: b.commands == 3000, 5), "it kept taking commands"
    assert board.wait_for(lambda b: not b.connected, 2)
