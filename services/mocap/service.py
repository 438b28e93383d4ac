"""The mocap reader: tip poses on ``mocap/tip``.

With ``--source twin`` the simulated measurement in each ``plant/state`` becomes one tip pose
(calibration offset added, frames counted, gaps reported as stale: a warning behind a wall-clock
plant, an info line behind a lockstep one, which is quiet between episodes).

With ``--source natnet`` (the real arm) each OptiTrack frame's rigid body of the tip becomes one
pose (axes mapped, m -> mm, offset added, ``frame`` = the NatNet frame number), labelled with the
episode and step of the newest ``plant/state`` (episode 0, step None before any); a frame where
the body is untracked or missing publishes nothing (see :class:`shared.hw.natnet_pose.TipTracker`).

With ``--calibrate`` (NatNet only) it opens no bus: it averages ``--calibrate-frames`` frames of
the straight arm's tip, prints the ``--offset-mm`` option that puts that tip at (0, 0, -L) and
exits (:mod:`shared.hw.calibration`).
"""

from __future__ import annotations

import ipaddress
import logging
import threading
import time
from typing import Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from services.shell import POLL_S, SingleWorkerSettings, declare_ready
from shared.arm.params import ArmParams
from shared.bus import open_bus
from shared.errors import EtdeepcError, InputError
from shared.hw.calibration import MIN_FRAMES, CalibrationError, calibrate
from shared.hw.natnet_pose import IDENTITY_AXES, TipTracker, axis_map
from shared.hw.natnet_reader import NatNetReader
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
    natnet_version: Literal["auto", "3.0", "3.1", "4.0", "4.1"] = Field(
        "auto", description="NatNet version of the stream; auto: ask the server's command port")
    natnet_server: str = Field("127.0.0.1", description="IPv4 address of the OptiTrack (Motive) host: answers the "
                               "version query and, in unicast, streams to us")
    natnet_interface: str = Field("0.0.0.0", description="local IPv4 address of the interface that receives the "
                                  "frames (multicast membership, unicast socket); 0.0.0.0: the kernel's choice")
    natnet_transport: Literal["multicast", "unicast"] = Field(
        "multicast", description="how Motive streams: to the multicast group, or to each connected client")
    natnet_axes: str = Field(IDENTITY_AXES, description="arm x,y,z from the mocap's axes, each of x, y, z once with "
                             "an optional sign (Motive's Y-up frame: x,-z,y)")
    calibrate: bool = Field(False, description="NatNet only: average calibrate_frames frames of the straight arm's "
                            "tip, print the --offset-mm that puts it at (0, 0, -L), and exit (no bus)")
    calibrate_frames: int = Field(240, ge=MIN_FRAMES, le=1_000_000,
                                  description="frames --calibrate averages (240: 2 s at 120 Hz)")

    @field_validator("natnet_axes")
    @classmethod
    def _axes(cls, value: str) -> str:
        try:
            axis_map(value)
        except InputError as exc:  # pydantic names the field itself
            raise ValueError(exc.message) from None
        return value

    @field_validator("natnet_interface", "natnet_group")
    @classmethod
    def _ipv4(cls, value: str, info: ValidationInfo) -> str:
        try:
            address = ipaddress.IPv4Address(value)
        except ValueError:
            raise ValueError(f"{value!r} is not an IPv4 address (give the interface's address, not its name)") from None
        if info.field_name == "natnet_group" and not address.is_multicast:
            raise ValueError(f"{value} is not a multicast address (224.0.0.0/4)")
        return value

    @model_validator(mode="after")
    def _calibrate_the_real_mocap(self) -> MocapSettings:
        if self.calibrate and self.source != "natnet":
            raise ValueError("calibrate: only the NatNet source is calibrated (the twin's tip needs no offset); "
                             "add --source natnet")
        return self


def pose_from_state(state: ArmState, frame: int, offset_mm: Vec3) -> TipPose:
    """The tip pose of one twin measurement (raises EtdeepcError if the state has none)."""
    if state.sim_tip_mm is None:
        raise EtdeepcError("plant state carries no simulated tip: with a real arm use --source natnet")
    x, y, z = (value + offset for value, offset in zip(state.sim_tip_mm, offset_mm, strict=True))
    return TipPose(episode=state.episode, step=state.step, frame=frame, x_mm=x, y_mm=y, z_mm=z,
                   fresh=state.fresh, source="twin")


def run(settings: MocapSettings, stop: threading.Event) -> int:
    """Forward twin measurements as tip poses until ``stop``."""
    if settings.calibrate:
        return run_calibration(settings, stop)
    if settings.source == "natnet":
        return run_natnet(settings, stop)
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


def open_reader(settings: MocapSettings) -> NatNetReader:
    """The NatNet reader the settings describe (not opened yet)."""
    return NatNetReader(version=settings.natnet_version, transport=settings.natnet_transport,
                        server=settings.natnet_server, command_port=settings.natnet_command_port,
                        group=settings.natnet_group, data_port=settings.natnet_data_port,
                        interface=settings.natnet_interface)


def run_natnet(settings: MocapSettings, stop: threading.Event) -> int:
    """Publish the OptiTrack tip body of every NatNet frame as a tip pose until ``stop``."""
    tracker = TipTracker(settings.rigid_body_id, settings.natnet_axes, settings.offset_mm)
    with open_bus(settings, "mocap") as bus, open_reader(settings) as reader:
        states = bus.latest(STATE)
        poses = bus.publisher(TIP)
        declare_ready(bus, settings)
        log.info("mocap (NatNet %d.%d, %s from %s) ready on %s", *reader.version, settings.natnet_transport,
                 settings.natnet_server, bus.key(TIP))
        episode, step = 0, None
        last_frame_at, stale = time.monotonic(), False
        while not stop.is_set():
            if (state := states.recv(0.0)) is not None:
                episode, step = state.episode, state.step
            frame = reader.newest(POLL_S)
            now = time.monotonic()
            if frame is None:
                if not stale and now - last_frame_at > settings.stale_after_s:
                    log.warning("no NatNet frame for %.1f s: the pose is stale (%d frames so far, %d malformed)",
                                now - last_frame_at, reader.frames, reader.malformed)
                    stale = True
                continue
            last_frame_at, stale = now, False
            if (pose := tracker.pose(frame, episode, step)) is not None:
                poses.put(pose)
        log.info("NatNet: %d frames, %d poses, %d untracked, %d without the body, %d malformed packets",
                 reader.frames, tracker.published, tracker.untracked, tracker.missing, reader.malformed)
    return 0


def run_calibration(settings: MocapSettings, stop: threading.Event) -> int:
    """Average ``calibrate_frames`` NatNet frames of the straight arm's tip, print the ``--offset-mm``
    option that puts it at (0, 0, -L) on stdout, and return 0 (1 when stopped first).

    Raises :class:`CalibrationError` when no tip (no frame, or none with the body tracked) comes
    for ``stale_after_s``, or the tip moved (:func:`shared.hw.calibration.calibrate`).
    """
    tracker = TipTracker(settings.rigid_body_id, settings.natnet_axes)  # no offset: that is what is measured
    straight = np.array([0.0, 0.0, -ArmParams().module.length_mm])
    tips: list[np.ndarray] = []
    with open_reader(settings) as reader:
        log.info("calibrating on %d frames of rigid body %d (NatNet %d.%d, %s from %s): keep the arm straight and "
                 "still", settings.calibrate_frames, settings.rigid_body_id, *reader.version,
                 settings.natnet_transport, settings.natnet_server)
        last_tip_at = time.monotonic()
        while len(tips) < settings.calibrate_frames:
            if stop.is_set():
                log.info("stopped after %d of %d frames; no offset", len(tips), settings.calibrate_frames)
                return 1
            frame = reader.newest(POLL_S)
            if frame is not None and (pose := tracker.pose(frame, 0, None)) is not None:
                tips.append(np.array([pose.x_mm, pose.y_mm, pose.z_mm]))
                last_tip_at = time.monotonic()
            elif time.monotonic() - last_tip_at > settings.stale_after_s:
                raise CalibrationError(
                    f"no tip of rigid body {settings.rigid_body_id} for {settings.stale_after_s:g} s after "
                    f"{len(tips)} of {settings.calibrate_frames} frames ({reader.frames} frames read: "
                    f"{tracker.untracked} untracked, {tracker.missing} without the body; "
                    f"{reader.malformed} malformed packets)")
    result = calibrate(np.array(tips), straight)
    log.info("the straight tip reads (%.3f, %.3f, %.3f) mm without an offset, spread (%.3f, %.3f, %.3f) mm over %d "
             "frames (%d untracked, %d without the body); with the offset it reads (%g, %g, %g) mm",
             *result.mean_mm, *result.spread_mm, result.frames, tracker.untracked, tracker.missing, *straight)
    print(result.option(), flush=True)  # the result, on stdout: for the mocap's command line
    return 0
