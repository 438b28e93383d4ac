"""The arm's stand-in: commands over the serial protocol move its steppers, whose tip comes back by
NatNet as the tendon twin puts it; and ``python -m services.hwtwin`` serves it until stopped."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from services.hwtwin.service import HardwareTwinSettings, stand_in
from services.shell import parse_settings
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.errors import InputError
from shared.hw.arm_stand_in import ArmStandIn
from shared.hw.natnet_reader import NatNetReader
from shared.hw.serial_arm import SerialArm

LOOPBACK = "127.0.0.1"
TARGET = np.array([600.0, -300.0, -300.0])


def reader_of(command_port: int) -> NatNetReader:
    return NatNetReader(transport="unicast", server=LOOPBACK, command_port=command_port, interface=LOOPBACK)


def tip_mm(reader: NatNetReader) -> np.ndarray:
    frame = reader.newest(2.0)
    assert frame is not None, "no NatNet frame within 2 s"
    return frame.rigid_bodies[1].position_m * 1000


def test_the_streamed_tip_follows_the_steppers_to_the_twin_tip_of_the_target() -> None:
    true_tip, _ = SimArm(ArmParams()).true_tip(TARGET)
    start = np.array([0.0, 0.0, -ArmParams().module.length_mm])
    noise = ArmParams().noise_std_mm
    # 400 steps/s and 2000 steps/s^2: the 600-step move takes 1.7 s
    with ArmStandIn(seed=3, boot_s=0.05, max_speed_steps_s=400.0, accel_steps_s2=2000.0,
                    natnet={"command_port": 0}) as arm, reader_of(arm.command_port) as reader, \
            SerialArm(arm.port, max_speed_steps_s=400.0, accel_steps_s2=2000.0) as serial_arm:
        np.testing.assert_allclose(tip_mm(reader), start, atol=6 * noise + 1e-3)
        serial_arm.step(TARGET)
        deadline = time.monotonic() + 5.0
        while arm.board.physical_positions()[0] < 0.25 * TARGET[0] and time.monotonic() < deadline:
            time.sleep(0.01)  # until the steppers are a quarter of the way (0.55 s)
        reader.newest(0.0)  # frames sent before
        moving = tip_mm(reader)
        assert arm.board.physical_positions()[0] < 0.75 * TARGET[0]  # the frame came while on the way
        assert 0.1 < np.linalg.norm(moving - start) / np.linalg.norm(true_tip - start) < 0.9
        assert arm.board.wait_until_at_rest(3.0)
        np.testing.assert_array_equal(arm.board.physical_positions(), TARGET)
        reader.newest(0.0)  # a frame sent before the steppers arrived
        arrived = np.mean([tip_mm(reader) for _ in range(20)], axis=0)
        np.testing.assert_allclose(arrived, true_tip, atol=3 * noise)  # the mean of 20 noisy frames
        assert np.linalg.norm(true_tip - start) > 10  # a move the check sees


def test_a_reboot_mid_move_leaves_the_tip_where_the_tendons_stopped() -> None:
    with ArmStandIn(seed=3, boot_s=0.05, max_speed_steps_s=1000.0, accel_steps_s2=4000.0,
                    natnet={"command_port": 0}) as arm, reader_of(arm.command_port) as reader:
        with SerialArm(arm.port, max_speed_steps_s=1000.0, accel_steps_s2=4000.0, home_on_close=False) as serial_arm:
            serial_arm.step(TARGET)
            time.sleep(0.2)  # let the steppers get on their way (the move takes 0.75 s)
        assert arm.board.wait_for(lambda board: not board.connected, 2)
        with SerialArm(arm.port, home_on_close=False):  # the reboot stops the motors where they are
            stopped = arm.board.physical_positions()
            assert arm.board.positions().tolist() == [0, 0, 0]
            assert np.abs(stopped).max() > 10, "stopped away from home"
            reader.newest(0.0)  # a frame sent before the reboot
            tip = np.mean([tip_mm(reader) for _ in range(20)], axis=0)
        true_tip, _ = SimArm(ArmParams()).true_tip(stopped)
        np.testing.assert_allclose(tip, true_tip, atol=3 * ArmParams().noise_std_mm)  # the mean of 20 noisy frames
        home, _ = SimArm(ArmParams()).true_tip(np.zeros(3))
        assert np.linalg.norm(true_tip - home) > 10 * ArmParams().noise_std_mm, "a pose the check tells from home"


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_the_command_serves_the_stand_in_until_stopped(tmp_path: Path, signum: int) -> None:
    ready = tmp_path / "hwtwin.json"
    child = subprocess.Popen([sys.executable, "-m", "services.hwtwin", "--boot-s", "0.05",
                              "--natnet-command-port", "0", "--ready-file", str(ready)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not ready.exists() and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ready.exists(), "no ready file within 30 s"
        served = json.loads(ready.read_text())
        with SerialArm(served["serial_port"]) as serial_arm, reader_of(served["natnet_command_port"]) as reader:
            assert serial_arm.step(np.array([1.0, 2.0, 3.0])).motor_steps.tolist() == [1, 2, 3]
            assert 1 in reader.newest(2.0).rigid_bodies
        child.send_signal(signum)
        assert child.wait(10) == 0
        assert "NatNet frames" in child.stderr.read()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
        child.stderr.close()


def test_a_command_port_in_use_ends_the_command_with_its_reason(tmp_path: Path) -> None:
    with ArmStandIn(boot_s=0.0, natnet={"command_port": 0}) as arm:
        result = subprocess.run([sys.executable, "-m", "services.hwtwin", "--natnet-command-port",
                                 str(arm.command_port)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "Address already in use" in result.stderr


@pytest.mark.parametrize(("options", "bitstream", "read_as"), [
    (["--natnet-bitstream", "3.1"], (3, 1), (3, 1)),  # Motive set to stream lower than it runs
    (["--natnet-bitstream", "3.1", "--natnet-bitstream-delay-s", "0.3"], (3, 1), (3, 1)),  # late, within the wait
    (["--natnet-version", "3.1", "--natnet-bitstream-reply", "unrecognized"], None, (3, 1)),  # an older server
])
def test_an_auto_reader_reads_the_version_the_stand_in_streams(options, bitstream, read_as) -> None:
    settings = parse_settings(HardwareTwinSettings, ["--boot-s", "0", "--natnet-command-port", "0", *options])
    with stand_in(settings) as arm, reader_of(arm.command_port) as reader:
        assert (arm.mocap.bitstream_delay_s, arm.mocap.bitstream_reply) == (
            settings.natnet_bitstream_delay_s, settings.natnet_bitstream_reply)  # the knobs reach the twin
        assert reader.given is None  # auto: asks the stand-in
        assert reader.server_info.version == arm.mocap.version
        assert reader.bitstream == bitstream and reader.version == read_as == arm.mocap.bitstream
        frame = reader.newest(2.0)
        assert frame is not None and 1 in frame.rigid_bodies
        assert reader.malformed == 0


@pytest.mark.parametrize(("fields", "field", "says"), [
    ({"natnet_bitstream": "4.2"}, "natnet_bitstream", "'4.1'"),
    ({"natnet_version": "3.1", "natnet_bitstream": "4.0"}, "natnet_bitstream", "above the native natnet_version 3.1"),
    ({"natnet_bitstream_reply": "maybe"}, "natnet_bitstream_reply", "'silent'"),
    ({"natnet_bitstream_delay_s": -0.1}, "natnet_bitstream_delay_s", "greater than or equal to 0"),
])
def test_bad_bitstream_settings_are_refused_naming_the_field(fields, field, says) -> None:
    with pytest.raises(ValidationError, match=says) as info:
        HardwareTwinSettings(**fields)
    assert info.value.errors()[0]["loc"] == (field,)


@pytest.mark.parametrize(("natnet", "field"), [
    ({"version": "3.1", "bitstream": "4.1"}, "bitstream"), ({"bitstream_reply": "maybe"}, "bitstream_reply"),
    ({"bitstream_delay_s": -0.1}, "bitstream_delay_s"),
])
def test_the_stand_in_refuses_bad_bitstream_knobs_naming_them(natnet, field) -> None:
    with pytest.raises(InputError) as info:
        ArmStandIn(boot_s=0.0, natnet=natnet)
    assert info.value.field == field
