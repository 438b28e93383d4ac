"""The mocap reader: tip poses on ``mocap/tip``.

Its source is the twin here: the simulated measurement in each ``plant/state`` becomes one tip
pose (calibration offset added, frames counted, gaps reported as stale: a warning behind a
wall-clock plant, an info line behind a lockstep one, which is quiet between episodes). The NatNet (OptiTrack)
reader of the hardware set-up plugs in as ``--source natnet``.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.shell import POLL_S, SingleWorkerSettings, declare_ready
from shared.bus import open_bus
from shared.errors import EtdeepcError
from shared.limits import WaitSeconds
from shared.messages import ArmState, TipPose, Vec3
from shared.topics import STATE, TIP

log = logging.getLogger(__name__)


class MocapSettings(SingleWorkerSettings):
    """Settings of the mocap service (env prefix ETDEEPC_MOCAP_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_MOCAP_", cli_prog_name="python -m services.mocap")

    source: Literal["twin", "natnet"] = Field("twin", description="where frames come from")
    offset_mm: Vec3 = Field((0.0, 0.0, 0.0), description="calibration offset added to every frame, mm")
    stale_after_s: WaitSeconds = Field(2.0, description="warn when no frame arrived for this long, s")
    natnet_group: str = Field("239.255.42.99", description="NatNet multicast group of the OptiTrack server")
    natnet_data_port: int = Field(1511, gt=0, lt=65536, description="NatNet data port (UDP)")
    natnet_command_port: int = Field(1510, gt=0, lt=65536, description="NatNet command port (UDP)")
    rigid_body_id: int = Field(1, ge=0, description="OptiTrack rigid body of the tip")


def pose_from_state(state: ArmState, frame: int, offset_mm: Vec3) -> TipPose:
    """The tip pose of one twin measurement (raises EtdeepcError if the state has none)."""
    if state.sim_tip_mm is None:
        raise EtdeepcError("plant state carries no simulated tip: with a real arm use --source natnet")
    x, y, z = (value + offset for value, offset in zip(state.sim_tip_mm, offset_mm, strict=True))
    return TipPose(episode=state.episode, step=state.step, frame=frame, x_mm=x, y_mm=y, z_mm=z,
                   fresh=state.fresh, source="twin")


def run(settings: MocapSettings, stop: threading.Event) -> int:
    """Forward twin measurements as tip poses until ``stop``."""
    if settings.source == "natnet":
        raise EtdeepcError("the NatNet reader is not part of this build yet; use --source twin")
    with open_bus(settings, "mocap") as bus:
        states = bus.fifo(STATE)
        poses = bus.publisher(TIP)
        declare_ready(bus, settings)
        log.info("mocap (twin source) ready on %s", bus.key(TIP))
        frame, last_frame_at, stale, clock = 0, time.monotonic(), False, "lockstep"
        while not stop.is_set():
            state = states.recv(POLL_S)
            now = time.monotonic()
            if state is None:
                if frame and not stale and now - last_frame_at > settings.stale_after_s:
                    if clock == "lockstep":  # the plant answers commands only: between episodes it is quiet
                        log.info("no frame for %.1f s (a lockstep plant is idle between episodes)",
                                 now - last_frame_at)
                    else:
                        log.warning("no frame for %.1f s: the pose is stale", now - last_frame_at)
                    stale = True
                continue
            clock = state.clock
            try:
                pose = pose_from_state(state, frame, settings.offset_mm)
            except EtdeepcError as exc:
                bus.report(exc, bus.key(STATE), "no_tip")
                continue
            poses.put(pose)
            frame, last_frame_at, stale = frame + 1, now, False
    return 0
