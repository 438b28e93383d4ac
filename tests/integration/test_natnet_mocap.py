"""The mocap service with ``--source natnet`` over the real router, fed by the NatNet twin over UDP."""

from __future__ import annotations

import logging
import threading
import time

import pytest
from pydantic import ValidationError

from services.mocap.service import MocapSettings
from services.mocap.service import run as run_mocap
from shared.bus import Bus
from shared.hw.natnet_reader import NatNetLinkError
from shared.hw.natnet_twin import NatNetTwin
from shared.messages import ArmState, TipPose
from shared.topics import STATE, TIP
from tests.integration.conftest import settings_for

MOCAP_MM = (5.0, 90.0, 7.0)  # as Motive streams it, Y up
AXES = "x,-z,y"
OFFSET_MM = (1.0, 2.0, -180.0)
ARM_MM = (6.0, -5.0, -90.0)  # mapped: (x, -z, y) + offset


def natnet_settings(bus_config, twin: NatNetTwin, **fields) -> MocapSettings:
    return settings_for(MocapSettings, bus_config, source="natnet", natnet_transport="unicast",
                        natnet_server="127.0.0.1", natnet_command_port=twin.command_port,
                        natnet_interface="127.0.0.1", natnet_axes=AXES, offset_mm=OFFSET_MM, **fields)


def pose_where(tips, accept, timeout_s: float = 5.0) -> TipPose:
    pose = tips.recv_where(accept, timeout_s)
    assert pose is not None, f"no such tip pose within {timeout_s} s"
    return pose


@pytest.fixture
def twin():
    with NatNetTwin(lambda: MOCAP_MM, version="4.1", rate_hz=120.0) as server:
        yield server


def test_frames_become_labelled_tip_poses_in_mm(services, bus: Bus, bus_config, twin):
    tips = bus.fifo(TIP)
    services(run_mocap, natnet_settings(bus_config, twin), "mocap")
    assert bus.wait_alive(["mocap"], 30)
    first = pose_where(tips, None)
    assert (first.episode, first.step, first.source, first.fresh) == (0, None, "natnet", True)  # before any state
    assert (first.x_mm, first.y_mm, first.z_mm) == pytest.approx(ARM_MM, abs=1e-3)
    assert 0 < first.frame <= twin.frames_sent  # the NatNet frame number

    states = bus.publisher(STATE)
    deadline = time.monotonic() + 10
    labelled = None
    while labelled is None and time.monotonic() < deadline:  # a put before the route is up may be lost: again
        states.put(ArmState(episode=3, step=5, motor_steps=(10.0, 0.0, -10.0), clock="wallclock"))
        labelled = tips.recv_where(lambda p: p.episode == 3, 1.0)
    assert labelled is not None and labelled.step == 5 and labelled.frame > first.frame
    assert (labelled.x_mm, labelled.y_mm, labelled.z_mm) == pytest.approx(ARM_MM, abs=1e-3)


def test_an_untracked_or_missing_body_is_not_published(services, bus: Bus, bus_config, twin, caplog):
    tips = bus.fifo(TIP)
    services(run_mocap, natnet_settings(bus_config, twin), "mocap")
    assert bus.wait_alive(["mocap"], 30)
    pose_where(tips, None)
    with caplog.at_level(logging.INFO, logger="shared.hw.natnet_pose"):
        gaps = []
        for state in ("untracked", "missing"):
            gone = twin.set_body(state)
            assert twin.wait_sent(gone + 24, 5)  # 0.2 s of frames without the body
            back = twin.set_body("tracked")
            gaps.append((gone, back))
            after = pose_where(tips, lambda p, back=back: p.frame > back)
            assert (after.x_mm, after.y_mm, after.z_mm) == pytest.approx(ARM_MM, abs=1e-3)
    seen = []
    while (pose := tips.recv(0.0)) is not None:
        seen.append(pose.frame)
    messages = [r.getMessage() for r in caplog.records]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2, warnings  # once per stretch, not once per frame
    assert "not tracked" in warnings[0] and "not in the frames" in warnings[1]
    assert sum("is back after" in m for m in messages) == 2
    # nothing of either stretch reached the bus (poses already queued were drained with `after`)
    assert all(not gone < frame <= back for frame in seen for gone, back in gaps)


def test_a_server_that_does_not_answer_stops_the_service(bus_config):
    with NatNetTwin(lambda: MOCAP_MM) as silent:
        port = silent.command_port
    settings = settings_for(MocapSettings, bus_config, source="natnet", natnet_transport="unicast",
                            natnet_server="127.0.0.1", natnet_command_port=port, natnet_interface="127.0.0.1")
    with pytest.raises(NatNetLinkError, match=f"no NAT_SERVERINFO from 127.0.0.1:{port} within 2 s"):
        run_mocap(settings, threading.Event())


@pytest.mark.parametrize(("field", "value", "says"), [
    ("natnet_axes", "x,y", "three axes"), ("natnet_axes", "x,-x,z", "exactly once"),
    ("natnet_axes", "x,w,z", "'w' is not one of x, y, z"), ("natnet_group", "10.1.2.3", "not a multicast"),
    ("natnet_interface", "eth0", "'eth0' is not an IPv4 address"), ("natnet_version", "4.2", "auto"),
])
def test_natnet_settings_are_checked_on_construction(field, value, says):
    with pytest.raises(ValidationError, match=says) as info:
        MocapSettings(**{field: value})
    assert info.value.errors()[0]["loc"] == (field,)
