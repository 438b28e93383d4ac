"""`etdeepc check-arm` over the real router: the serial plant and the NatNet mocap against the arm's stand-in."""

from __future__ import annotations

import itertools
import json
import threading

import pytest

from services.cli.main import main
from services.mocap.service import MocapSettings
from services.mocap.service import run as run_mocap
from services.plant.service import PlantSettings
from services.plant.service import run as run_plant
from shared.hw.arm_stand_in import ArmStandIn
from shared.messages import ArmCommand, ResetRequest
from shared.topics import COMMAND, RESET, STATE
from tests.integration.conftest import settings_for

SPEED, ACCEL = 100_000.0, 1_000_000.0  # steppers that finish a pull well within one 0.1 s step
FAST = ["--stepper-speed-steps-s", str(SPEED), "--stepper-accel-steps-s2", str(ACCEL), "--settle-s", "0.1"]


@pytest.mark.parametrize(("mocap_axes", "status", "corrected"), [("x,y,z", 0, "x,y,z"), ("y,-x,z", 1, "x,y,z")])
def test_check_arm_passes_the_right_mapping_and_names_the_fix_of_a_wrong_one(services, bus_config, endpoint, capsys,
                                                                             mocap_axes, status, corrected) -> None:
    with ArmStandIn(seed=0, boot_s=0.05, max_speed_steps_s=SPEED, accel_steps_s2=ACCEL,
                    natnet={"command_port": 0}) as arm:  # it streams the tip in the arm's frame
        running = [
            services(run_plant, settings_for(PlantSettings, bus_config, arm="serial", serial_port=arm.port,
                                             clock="wallclock", rate_hz=10.0, banner_timeout_s=2.0,
                                             stepper_speed_steps_s=SPEED, stepper_accel_steps_s2=ACCEL), "plant"),
            services(run_mocap, settings_for(MocapSettings, bus_config, source="natnet", natnet_transport="unicast",
                                             natnet_server="127.0.0.1", natnet_command_port=arm.command_port,
                                             natnet_interface="127.0.0.1", natnet_axes=mocap_axes), "mocap")]
        rc = main(["check-arm", "--connect", endpoint, "--rate-hz", "10", *FAST, "--axes", mocap_axes,
                   "--wait-s", "30", "--json"])
        for service in running:  # before the stand-in goes: the plant homes the arm as it stops
            assert service.stop() == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == status and result["ok"] is (status == 0) and result["corrected_axes"] == corrected
    assert max(map(abs, result["turns_deg"])) < 2.0 and all(0.9 < scale < 1.1 for scale in result["scales"])
    assert result["hold_steps"] == 3 and result["tail_steps"] == 1  # 0.2 s for a 0.04 s move and 0.1 s to settle
    if status:
        assert result["problems"][0].startswith(f"the displacements match the twin's with the axes permuted: use "
                                                f"--natnet-axes {corrected}")


def test_check_arm_leaves_a_plant_alone_that_another_client_drives_or_whose_mocap_is_gone(
        services, bus, bus_config, endpoint, capsys) -> None:
    services(run_plant, settings_for(PlantSettings, bus_config, clock="wallclock", rate_hz=10.0), "plant")
    assert main(["check-arm", "--connect", endpoint, "--wait-s", "1"]) == 3
    assert "mocap" in capsys.readouterr().err
    services(run_mocap, settings_for(MocapSettings, bus_config), "mocap")
    bus.client(RESET, 10).call(ResetRequest(episode=5))
    commands, done = bus.publisher(COMMAND), threading.Event()

    def drive() -> None:  # another client's episode, a step every 0.05 s
        for step in itertools.count():
            if done.wait(0.05):
                return
            commands.put(ArmCommand(episode=5, step=step, motor_steps=(100.0, 0.0, 0.0)))

    driver = threading.Thread(target=drive, daemon=True)
    driver.start()
    try:
        assert main(["check-arm", "--connect", endpoint, "--wait-s", "30", *FAST]) == 2
    finally:
        done.set()
        driver.join()
    assert "the plant is being driven (episode 5, step " in capsys.readouterr().err


def test_an_interrupted_check_sends_the_arm_home(services, bus, bus_config, endpoint, monkeypatch) -> None:
    from services.cli import check_arm

    services(run_plant, settings_for(PlantSettings, bus_config, clock="wallclock", rate_hz=10.0), "plant")
    services(run_mocap, settings_for(MocapSettings, bus_config), "mocap")
    states = bus.fifo(STATE)
    measure = check_arm.measure_moves

    def interrupted(arm, pulls, hold, tail, on_step):
        def step_then_stop(done: int, total: int) -> None:
            on_step(done, total)
            if done == hold + 2:  # during the first pull
                raise KeyboardInterrupt

        return measure(arm, pulls, hold, tail, on_step=step_then_stop)

    monkeypatch.setattr(check_arm, "measure_moves", interrupted)
    assert main(["check-arm", "--connect", endpoint, "--rate-hz", "10", *FAST]) == 130
    pulled = states.recv_where(lambda state: state.motor_steps == (400.0, 0.0, 0.0), 5.0)
    assert pulled is not None
    homed = states.recv_where(lambda state: state.step == -1, 5.0)  # the held samples of the pull come first
    assert homed is not None and homed.episode == pulled.episode and homed.motor_steps == (0.0, 0.0, 0.0)


def test_a_check_whose_plant_another_client_takes_stops_and_leaves_the_plant_to_it(services, bus, bus_config,
                                                                                   endpoint, monkeypatch, capsys):
    from services.cli import check_arm

    services(run_plant, settings_for(PlantSettings, bus_config, clock="wallclock", rate_hz=10.0), "plant")
    services(run_mocap, settings_for(MocapSettings, bus_config), "mocap")
    states, reset = bus.fifo(STATE), bus.client(RESET, 10)
    measure = check_arm.measure_moves

    def taken(arm, pulls, hold, tail, on_step):
        def step_then_take(done: int, total: int) -> None:
            if done == hold + 2:
                reset.call(ResetRequest(episode=9))  # another client's episode
            on_step(done, total)

        return measure(arm, pulls, hold, tail, on_step=step_then_take)

    monkeypatch.setattr(check_arm, "measure_moves", taken)
    assert main(["check-arm", "--connect", endpoint, "--rate-hz", "10", *FAST]) == 2
    assert "another client took the plant (its episode 9, step -1)" in capsys.readouterr().err
    assert states.recv_where(lambda state: state.episode == 9, 5.0) is not None
    assert states.recv_where(lambda state: state.episode != 9, 1.0) is None, "the check did not reset it back"


def test_check_arm_without_a_plant_says_so_and_bad_input_is_named(endpoint, capsys) -> None:
    assert main(["check-arm", "--connect", endpoint, "--wait-s", "0.5"]) == 3
    assert "the plant is not alive after 0.5 s" in capsys.readouterr().err
    assert main(["check-arm", "--axes", "x,x,z"]) == 2
    assert "axes: 'x,x,z': each of x, y, z must appear exactly once" in capsys.readouterr().err
    assert main(["check-arm", "--pull-steps", "5000"]) == 2
    assert "pull_steps: 5000 is outside (0, 3200] steps" in capsys.readouterr().err
