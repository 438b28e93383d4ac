"""The plant service with ``--arm serial``, on the test's router, driving the firmware twin on a real pty."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from pydantic import ValidationError

from services.plant.service import PlantSettings
from services.plant.service import run as run_plant
from shared.bus import Bus
from shared.hw.arduino import move_time
from shared.hw.firmware_twin import FirmwareTwin
from shared.hw.serial_arm import SerialLinkError
from shared.messages import ArmCommand, ResetRequest
from shared.topics import COMMAND, ERRORS, RESET, STATE
from tests.integration.conftest import RunningService, settings_for

SPEED, ACCEL = 2000.0, 20000.0  # fast steppers: a move of 600 steps takes 0.4 s


@pytest.fixture
def board() -> Iterator[FirmwareTwin]:
    with FirmwareTwin(boot_s=0.05, max_speed_steps_s=SPEED, accel_steps_s2=ACCEL) as twin:
        yield twin


@pytest.fixture
def serial_plant(board: FirmwareTwin, services, bus: Bus, bus_config) -> Callable[..., RunningService]:
    """Start the plant on the twin's port (torn down before the twin: this fixture comes after it)."""

    def start(**fields: object) -> RunningService:
        options = {"arm": "serial", "serial_port": board.port, "clock": "wallclock", "rate_hz": 4.0,
                   "banner_timeout_s": 2.0, "echo_timeout_s": 1.0, "stepper_speed_steps_s": SPEED,
                   "stepper_accel_steps_s2": ACCEL, **fields}
        service = services(run_plant, settings_for(PlantSettings, bus_config, **options), "plant")
        bus.wait_alive(["plant"], 30)
        return service

    return start


def test_a_reset_homes_the_arm_and_a_command_is_answered_with_the_echoed_steps(serial_plant, board, bus) -> None:
    serial_plant()
    states, commands = bus.fifo(STATE), bus.publisher(COMMAND)
    assert commands.wait_for_subscribers(5)
    reset = bus.client(RESET, 10)
    first = reset.call(ResetRequest(episode=1))
    assert (first.step, first.motor_steps, first.sim_tip_mm, first.clock) == (-1, (0.0, 0.0, 0.0), None, "wallclock")
    commands.put(ArmCommand(episode=1, step=0, motor_steps=(600.4, -50.6, 0.0)))
    state = states.recv_where(lambda s: s.step == 0, 5)
    assert (state.episode, state.motor_steps, state.sim_tip_mm, state.fk_branch) == (1, (600.0, -51.0, 0.0), None, None)
    assert board.targets.tolist() == [600, -51, 0]
    assert board.wait_until_at_rest(5)
    start = time.monotonic()
    again = reset.call(ResetRequest(episode=2))  # answered once the arm should be home
    assert time.monotonic() - start >= move_time(600, SPEED, ACCEL)
    assert again.step == -1 and board.targets.tolist() == [0, 0, 0]
    np.testing.assert_array_equal(board.positions(), 0.0)


def test_the_watchdog_homes_the_arm_after_silence_and_holds_it_there(serial_plant, board, bus, caplog) -> None:
    serial_plant(watchdog_s=0.5)
    states, commands = bus.fifo(STATE), bus.publisher(COMMAND)
    assert commands.wait_for_subscribers(5)
    bus.client(RESET, 10).call(ResetRequest(episode=1))
    with caplog.at_level(logging.WARNING, logger="shared.plant_host"):
        commands.put(ArmCommand(episode=1, step=0, motor_steps=(300.0, 0.0, 0.0)))
        sent = time.monotonic()
        assert states.recv_where(lambda s: s.step == 0, 5).motor_steps == (300.0, 0.0, 0.0)
        homed = states.recv_where(lambda s: s.motor_steps == (0.0, 0.0, 0.0), 5)
        waited = time.monotonic() - sent
    assert homed.step == 0 and 0.5 <= waited < 3.0
    assert board.targets.tolist() == [0, 0, 0]
    assert [r.getMessage() for r in caplog.records if "homing the arm" in r.getMessage()] == [
        "no command for 0.5 s after step 0 of episode 1: homing the arm (the agent stopped or died mid-episode)"]
    held = states.recv(5)  # the next held sample holds home
    assert held.step == 0 and held.motor_steps == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("home", [True, False])
def test_a_stopped_service_homes_the_arm_unless_told_not_to(serial_plant, board, bus, home: bool) -> None:
    plant = serial_plant(watchdog_s=0.0, home_on_exit=home)
    states, commands = bus.fifo(STATE), bus.publisher(COMMAND)
    assert commands.wait_for_subscribers(5)
    commands.put(ArmCommand(episode=1, step=0, motor_steps=(250.0, 0.0, -100.0)))
    assert states.recv_where(lambda s: s.step == 0, 5) is not None
    assert plant.stop() == 0  # the stop flag is what SIGTERM sets
    assert board.wait_for(lambda b: not b.connected, 5)
    assert board.targets.tolist() == ([0, 0, 0] if home else [250, 0, -100])


def test_a_narrower_range_refuses_commands_beyond_it_before_the_board(serial_plant, board, bus) -> None:
    serial_plant(max_abs_steps=400, watchdog_s=0.0)
    states, commands, errors = bus.fifo(STATE), bus.publisher(COMMAND), bus.fifo(ERRORS["plant"])
    assert commands.wait_for_subscribers(5)
    bus.client(RESET, 10).call(ResetRequest(episode=1))
    commands.put(ArmCommand(episode=1, step=0, motor_steps=(401.0, 0.0, 0.0)))
    report = errors.recv(5)
    assert report.kind == "invalid_command" and "outside the plant's range +-400 steps" in report.message
    commands.put(ArmCommand(episode=1, step=1, motor_steps=(-400.0, 0.0, 0.0)))
    assert states.recv_where(lambda s: s.step >= 0, 5).motor_steps == (-400.0, 0.0, 0.0)
    assert board.commands == 2 and board.targets.tolist() == [-400, 0, 0], "the reset's home, then step 1 alone"


@pytest.mark.parametrize("fault", ["mute", "gone"])
def test_a_lost_link_ends_the_service_with_an_error_naming_the_port(serial_plant, board, bus, fault: str) -> None:
    plant = serial_plant(echo_timeout_s=0.3)
    commands = bus.publisher(COMMAND)
    assert commands.wait_for_subscribers(5)
    port = board.port
    if fault == "mute":
        board.mute = True
    else:
        board.close()  # the USB cable pulled: the command finds the port gone
    commands.put(ArmCommand(episode=1, step=0, motor_steps=(10.0, 0.0, 0.0)))
    plant.thread.join(10)
    assert not plant.thread.is_alive(), "the service ended by itself"
    error = plant.result.pop("error")  # taken, so that teardown does not raise it again
    assert isinstance(error, SerialLinkError) and error.port == port and port in str(error)
    assert ("no echo" if fault == "mute" else "link lost") in str(error)


def test_a_lost_link_during_a_reset_fails_it_and_ends_the_service(serial_plant, board, bus) -> None:
    from shared.codec import RemoteError

    plant = serial_plant(echo_timeout_s=0.3)
    board.mute = True
    with pytest.raises(RemoteError, match=board.port):
        bus.client(RESET, 10).call(ResetRequest(episode=1))
    plant.thread.join(10)
    assert not plant.thread.is_alive()
    assert isinstance(plant.result.pop("error"), SerialLinkError)


def test_no_banner_ends_the_service_before_it_declares_itself(board, bus_config) -> None:
    board.banner = None
    settings = settings_for(PlantSettings, bus_config, arm="serial", serial_port=board.port, clock="wallclock",
                            banner_timeout_s=0.3)
    with pytest.raises(SerialLinkError, match="no ready banner"):
        run_plant(settings, threading.Event())


def test_the_real_arm_is_refused_in_lockstep() -> None:
    with pytest.raises(ValidationError, match="clock: the real arm runs on a wall clock"):
        PlantSettings(arm="serial")
    assert PlantSettings(arm="serial", clock="wallclock").watchdog_s == 2.0
