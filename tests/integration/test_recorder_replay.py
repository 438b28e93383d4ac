"""Recorder and replay: real MCAP files, one channel per key, byte-identical round trip, crash safety."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.recorder.service import RecorderSettings
from services.recorder.service import run as run_recorder
from services.replay.selection import Selection
from services.replay.service import ReplaySettings
from services.replay.service import run as run_replay
from shared.bus import Bus
from shared.errors import EtdeepcError, InputError
from shared.messages import ArmCommand, ArmState, EpisodeRequest, StatusRequest, TipPose
from shared.recorded_episode import rebuild_episode
from shared.recording import summarize
from shared.recording_read import RecordedMessage, read_recording
from shared.topics import DECISION, EPISODE, RECORDER_STATUS, RUN, STATE, TIP
from tests.integration.conftest import settings_for, start_loop_services

ROOT = Path(__file__).resolve().parents[2]


def wait_recorded(bus: Bus, count: int, timeout_s: float = 20.0) -> dict[str, int]:
    """Poll ``recorder/status`` until it has written ``count`` messages."""
    status = bus.client(RECORDER_STATUS, 2)
    deadline = time.monotonic() + timeout_s
    while True:
        reply = status.call(StatusRequest())
        if reply.messages >= count:
            return reply.per_key
        assert time.monotonic() < deadline, f"the recorder wrote {reply.messages} of {count} messages in {timeout_s} s"
        time.sleep(0.02)


@pytest.fixture
def recorded_episode(services, bus: Bus, bus_config, dataset_file, tmp_path):
    """A 30-step lockstep episode recorded to MCAP; returns (file, summary)."""
    path = tmp_path / "episode.mcap"
    recorder = services(run_recorder, settings_for(RecorderSettings, bus_config, out=path), "recorder")
    loop = start_loop_services(services, bus_config, dataset_file)
    bus.wait_alive(["plant", "mocap", "solver", "agent", "recorder"], 30)
    summaries = bus.fifo(EPISODE)
    summary = bus.client(RUN, 60).call(EpisodeRequest(policy="threshold:0.3", steps=30, seed=2))
    assert summaries.recv(5) == summary
    wait_recorded(bus, 30 * 4 + 2 + 1)  # decision, command, state, tip per step; start state and tip; summary
    for service in (*loop, recorder):
        service.stop()
    return path, summary


def test_recording_has_a_channel_per_key_with_json_schemas(recorded_episode):
    path, summary = recorded_episode
    recording = read_recording(path)
    assert recording.complete
    assert recording.metadata["etdeepc"]["arm_id"] == "arm0" and recording.metadata["etdeepc"]["git_revision"]
    assert recording.metadata["etdeepc"]["command"].startswith("python -m services.recorder")  # not __main__.py
    counts = summarize(recording)["per_key"]
    assert counts == {"softarm/arm0/agent/decision": 30, "softarm/arm0/agent/episode": 1,
                      "softarm/arm0/mocap/tip": 31, "softarm/arm0/plant/command": 30, "softarm/arm0/plant/state": 31}
    from mcap.reader import make_reader

    with path.open("rb") as handle:
        info = make_reader(handle).get_summary()
    assert {c.message_encoding for c in info.channels.values()} == {"json"}
    schemas = {s.name: s for s in info.schemas.values()}
    assert set(schemas) == {"TriggerDecision", "EpisodeSummary", "TipPose", "ArmCommand", "ArmState"}
    assert all(s.encoding == "jsonschema" for s in schemas.values())
    assert "x_mm" in json.loads(schemas["TipPose"].data)["properties"]
    log, recorded_summary = rebuild_episode(recording)
    assert recorded_summary == summary
    metrics = log.metrics()
    assert metrics["steps"] == 30
    for key in ("rmse_mm", "rmse_full_mm", "trigger_rate", "return"):
        assert metrics[key] == pytest.approx(getattr(summary, "return_" if key == "return" else key), abs=1e-12)


def test_replay_round_trip_is_byte_identical(recorded_episode, services, bus: Bus, bus_config, tmp_path):
    path, _ = recorded_episode
    again = tmp_path / "again.mcap"
    recorder = services(run_recorder, settings_for(RecorderSettings, bus_config, out=again), "recorder-2")
    bus.wait_alive(["recorder"], 30)
    replay = services(run_replay, settings_for(ReplaySettings, bus_config, file=path, speed=0, wait_for=["recorder"]))
    original = read_recording(path)
    wait_recorded(bus, len(original.messages))
    assert replay.stop() == 0
    recorder.stop()
    copy = read_recording(again)
    assert [(m.key, m.data) for m in copy.messages] == [(m.key, m.data) for m in original.messages]
    assert summarize(copy)["per_key"] == summarize(original)["per_key"]


def test_replay_selected_keys_in_real_time_drives_a_subscriber(recorded_episode, services, bus: Bus, bus_config):
    path, _ = recorded_episode
    tips = bus.fifo(TIP)
    states = bus.fifo(STATE)
    start = time.monotonic()
    replay = services(run_replay, settings_for(ReplaySettings, bus_config, file=path, speed=20.0,
                                               keys=["softarm/*/mocap/**"]))
    got = [tips.recv(5) for _ in range(31)]
    assert replay.stop() == 0
    recorded = [m for m in read_recording(path).messages if m.key.endswith("mocap/tip")]
    assert [TipPose.model_validate_json(m.data) for m in recorded] == got
    span_s = (recorded[-1].log_time_ns - recorded[0].log_time_ns) / 1e9
    assert time.monotonic() - start >= span_s / 20 * 0.9  # paced, not dumped
    assert states.recv(0.2) is None  # keys outside the selection stay quiet


def _recorder_process(endpoint: str, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.recorder", "--connect", endpoint, "--out", str(out),
                             "--flush-interval-s", "0.1", *extra], cwd=ROOT, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("how", ["sigterm", "sigkill"])
def test_recorder_process_finishes_on_sigterm_and_loses_little_when_killed(endpoint, bus: Bus, tmp_path, how):
    out = tmp_path / f"{how}.mcap"
    process = _recorder_process(endpoint, out)
    try:
        bus.wait_alive(["recorder"], 30)
        tips = bus.publisher(TIP, express=False, block=True)
        assert tips.wait_for_subscribers(10)
        for frame in range(500):
            tips.put(TipPose(frame=frame, x_mm=frame * 1e-3, y_mm=0.0, z_mm=-93.0))
        bus.publisher(DECISION)  # declared, never used: no channel appears for it
        assert wait_recorded(bus, 500) == {"softarm/arm0/mocap/tip": 500}
        deadline = time.monotonic() + 10
        while len(read_recording(out).messages) < 500:  # written, now flushed: everything is on disk
            assert time.monotonic() < deadline, "the recorder did not flush its 500 messages within 10 s"
            time.sleep(0.05)
        os.kill(process.pid, signal.SIGTERM if how == "sigterm" else signal.SIGKILL)
        process.wait(15)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    recording = read_recording(out)
    assert len(recording.messages) == 500
    assert [TipPose.model_validate_json(m.data).frame for m in recording.messages] == list(range(500))
    assert recording.complete is (how == "sigterm")
    assert process.returncode == (0 if how == "sigterm" else -signal.SIGKILL)


def test_unknown_keys_are_reported_and_not_recorded(services, bus: Bus, bus_config, tmp_path):
    from shared.topics import ERRORS

    out = tmp_path / "unknown.mcap"
    recorder = services(run_recorder, settings_for(RecorderSettings, bus_config, out=out), "recorder")
    bus.wait_alive(["recorder"], 30)
    errors = bus.fifo(ERRORS["recorder"])
    with Bus(bus_config, "replay") as other:
        odd, tips = other.raw_publisher("softarm/arm0/plant/temperature"), other.publisher(TIP)
        assert odd.wait_for_subscribers(5) and tips.wait_for_subscribers(5)
        odd.put(b'{"celsius": 21}', "application/json")
        odd.put(b'{"celsius": 22}', "application/json")
        tips.put(TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0))
        assert errors.recv(5).kind == "unknown_key"
        counts = wait_recorded(bus, 2)
    assert counts == {"softarm/arm0/mocap/tip": 1, "softarm/arm0/recorder/error": 1}
    assert bus.client(RECORDER_STATUS, 2).call(StatusRequest()).unknown_keys == 2
    recorder.stop()
    keys = {m.key for m in read_recording(out).messages}
    assert sorted(keys) == ["softarm/arm0/mocap/tip", "softarm/arm0/recorder/error"]


def test_invalid_payloads_are_reported_and_not_recorded(services, bus: Bus, bus_config, tmp_path):
    from shared.codec import decode, encode
    from shared.messages import ArmCommand
    from shared.topics import ERRORS, model_for_key

    out = tmp_path / "invalid.mcap"
    recorder = services(run_recorder, settings_for(RecorderSettings, bus_config, out=out), "recorder")
    bus.wait_alive(["recorder"], 30)
    errors = bus.fifo(ERRORS["recorder"])
    with Bus(bus_config, "mocap") as other:
        raw, tips = other.raw_publisher(TIP.key()), other.publisher(TIP)
        assert raw.wait_for_subscribers(5) and tips.wait_for_subscribers(5)
        raw.put(b"\xff\xfe not json", "application/octet-stream")
        raw.put(b'{"x_mm": "1.5", "y_mm": 0, "z_mm": 0}', "application/json;TipPose")  # a string is no JSON number
        raw.put(encode(ArmCommand(step=0, motor_steps=(1.0, 2.0, 3.0))), "application/json;ArmCommand")
        tips.put(TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0))
        assert [errors.recv(5).kind for _ in range(3)] == ["invalid_message"] * 3
        counts = wait_recorded(bus, 4)
    status = bus.client(RECORDER_STATUS, 2).call(StatusRequest())
    assert status.messages == sum(status.per_key.values()) == 4  # the refused payloads are not counted
    recorder.stop()
    assert counts == {"softarm/arm0/mocap/tip": 1, "softarm/arm0/recorder/error": 3}
    for message in read_recording(out).messages:  # what a json channel with the model's schema can decode
        decode(model_for_key(message.key), message.data, message.key, message.encoding, strict=True)


def test_a_recording_removed_under_the_recorder_is_reported_lost(services, bus: Bus, bus_config, tmp_path):
    out = tmp_path / "removed.mcap"
    recorder = services(run_recorder, settings_for(RecorderSettings, bus_config, out=out, flush_interval_s=0.05),
                        "recorder")
    bus.wait_alive(["recorder"], 30)
    with Bus(bus_config, "mocap") as other:
        tips = other.publisher(TIP)
        assert tips.wait_for_subscribers(5)
        tips.put(TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0))
        wait_recorded(bus, 1)
        out.unlink()
        tips.put(TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0))
        wait_recorded(bus, 2)
    time.sleep(0.2)  # a flush or two with the file gone
    assert recorder.stop() == 2 and not out.exists()


def test_a_recording_that_appears_after_the_recorders_check_is_not_overwritten(bus, tmp_path):
    """Two recorders started at once on one file both pass the check at start; the file is then
    created exclusively, so the second is refused, naming ``out``, and the first's bytes stay."""
    from services.recorder.service import Recorder

    out = tmp_path / "same.mcap"
    first = Recorder(RecorderSettings(out=out), bus)
    first.writer.flush()
    written = out.read_bytes()
    with pytest.raises(InputError) as info:
        Recorder(RecorderSettings(out=out), bus)
    assert info.value.field == "out" and "does not overwrite" in str(info.value)
    assert out.read_bytes() == written
    first.writer.close()


def test_an_output_the_recorder_cannot_write_is_named_and_left_alone(bus_config):
    unwritable = Path("/proc/etdeepc-recording.mcap")  # no one may create a file there, not even root
    with pytest.raises(InputError) as info:
        run_recorder(settings_for(RecorderSettings, bus_config, out=unwritable), threading.Event())
    assert info.value.field == "out" and "cannot write it" in str(info.value)
    assert not unwritable.exists()


def test_replay_refuses_what_it_cannot_replay(recorded_episode, tmp_path):
    path, _ = recorded_episode
    with pytest.raises(EtdeepcError, match="none of its"):
        run_replay(ReplaySettings(file=path, keys=["softarm/*/nothing/**"]), threading.Event())
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording")
    with pytest.raises(EtdeepcError, match="not an MCAP file"):
        run_replay(ReplaySettings(file=text), threading.Event())


def _on(path: str, message, log_time_ns: int = 0) -> RecordedMessage:
    from shared.codec import encode

    return RecordedMessage(f"softarm/arm0/{path}", log_time_ns, log_time_ns, encode(message), None, None)


def _announcement():
    from shared.messages import PolicyAnnouncement

    return PolicyAnnouncement(job_id="j", path="p.zip", sha256="0" * 64, algorithm="ppo", rho=1.0, seed=0, steps=200)


def test_replay_holds_back_policy_announcements_unless_its_keys_name_them():
    pose = TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0)
    recording = [_on("mocap/tip", pose, 5), _on("trainer/policy", _announcement(), 6),
                 _on("plant/temperature", pose, 7)]
    selection = Selection([])
    assert [selection.add(m) for m in recording] == [True, False, False]  # it would switch a running agent
    assert selection.held == 1 and selection.count == 1 and selection.read == 3
    assert selection.unknown == {"softarm/arm0/plant/temperature"} and selection.undecodable == {}
    assert list(selection.keys) == ["softarm/arm0/mocap/tip"] and selection.first_ns == 5
    named = Selection(["softarm/*/trainer/**"])
    assert [named.add(m) for m in recording] == [False, True, False]
    assert named.held == 0 and list(named.keys) == ["softarm/arm0/trainer/policy"] and named.first_ns == 6
    assert named.unknown == set()  # a key outside the patterns is not looked at


def test_replay_leaves_out_payloads_that_are_not_their_keys_messages():
    """An intact file may still hold bytes no receiver could take (another writer's CBOR, say)."""
    tip = "softarm/arm0/mocap/tip"
    bad = [RecordedMessage(tip, 1, 1, payload, None, None)
           for payload in (b"\xa3ax\x00", b'{"x_mm": "0", "y_mm": 0, "z_mm": -93}')]  # CBOR; a number as a string
    good = _on("mocap/tip", TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0), 2)
    selection = Selection([])
    assert [selection.add(m) for m in (*bad, good)] == [False, False, True]
    assert selection.undecodable == {tip: 2} and selection.count == 1 and selection.first_ns == 2


def test_replay_selects_by_pattern_in_file_order():
    pose = TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0)
    recording = [_on("plant/state", ArmState(step=0, motor_steps=(0.0, 0.0, 0.0)), 1), _on("mocap/tip", pose, 2),
                 _on("plant/command", ArmCommand(step=0, motor_steps=(1.0, 2.0, 3.0)), 3),
                 _on("mocap/tip", pose, 4)]
    selection = Selection(["softarm/*/mocap/**", "softarm/arm0/plant/state"])
    assert [selection.add(m) for m in recording] == [True, True, False, True]
    assert list(selection.keys) == ["softarm/arm0/plant/state", "softarm/arm0/mocap/tip"]
    assert (selection.count, selection.read, selection.first_ns) == (3, 4, 1)
    assert Selection(["softarm/arm1/**"]).add(recording[1]) is False  # another arm's keys


def test_a_recording_that_starts_mid_episode_is_named_not_plotted(recorded_episode, tmp_path):
    from shared.recording import RecordingWriter

    path, summary = recorded_episode
    late = tmp_path / "late.mcap"
    writer = RecordingWriter(late)
    for message in read_recording(path).messages[40:]:  # the recorder came up during the episode
        writer.write(message.key, message.data, message.log_time_ns)
    writer.close()
    with pytest.raises(EtdeepcError, match="no .* of step 0"):
        rebuild_episode(read_recording(late), summary.episode)


def test_a_step_is_rebuilt_from_its_first_pose(recorded_episode, tmp_path):
    """A wall-clock plant samples a held command again under the same step; the agent read the first."""
    from shared.codec import encode
    from shared.recording import RecordingWriter

    path, summary = recorded_episode
    recording = read_recording(path)
    tips = [m for m in recording.messages if m.key.endswith("/mocap/tip")]
    last = TipPose.model_validate_json(tips[-1].data)
    again = last.model_copy(update={"x_mm": last.x_mm + 5.0})
    resampled = tmp_path / "resampled.mcap"
    writer = RecordingWriter(resampled)
    for message in recording.messages:
        writer.write(message.key, message.data, message.log_time_ns)
    writer.write(tips[-1].key, encode(again), tips[-1].log_time_ns + 1)
    writer.close()
    log, _ = rebuild_episode(read_recording(resampled), summary.episode)
    assert log.metrics()["rmse_mm"] == summary.rmse_mm


def test_a_step_of_a_streaming_mocap_is_rebuilt_from_its_last_frame(recorded_episode, tmp_path):
    """NatNet labels every frame with the last step applied: the first is the arm setting off, the last
    the arm as it stood when the next command came; after the summary, the arm held (or homed) after the end."""
    from shared.codec import encode
    from shared.recording import RecordingWriter

    path, summary = recorded_episode
    messages = read_recording(path).messages
    assert messages[-1].key.endswith("/agent/episode")  # the summary comes last
    streamed = tmp_path / "streamed.mcap"
    writer = RecordingWriter(streamed)
    for message in messages:
        if not message.key.endswith("/mocap/tip"):
            writer.write(message.key, message.data, message.log_time_ns)
            continue
        tip_key, last = message.key, TipPose.model_validate_json(message.data).model_copy(update={"source": "natnet"})
        for k, dx_mm in enumerate((0.0, 1.0)):  # two frames a step, the second 1 mm further along x
            writer.write(tip_key, encode(last.model_copy(update={"x_mm": last.x_mm + dx_mm})), message.log_time_ns + k)
    homed = last.model_copy(update={"x_mm": 0.0, "y_mm": 0.0, "z_mm": -93.0})  # still labelled with the last step
    writer.write(tip_key, encode(homed), messages[-1].log_time_ns + 1)
    writer.close()
    log, _ = rebuild_episode(read_recording(streamed), summary.episode)
    twin_log, _ = rebuild_episode(read_recording(path), summary.episode)
    np.testing.assert_allclose(log.arrays()["y_mm"], twin_log.arrays()["y_mm"] + [1.0, 0.0, 0.0])


def test_replay_speed_divides_the_recorded_time_span(services, bus: Bus, bus_config, tmp_path):
    """Two poses recorded 60 s apart, replayed at speed 600: both arrive 0.1 s apart, not a minute, nor at once."""
    from shared.codec import encode
    from shared.recording import RecordingWriter

    path = tmp_path / "slow.mcap"
    writer = RecordingWriter(path)
    poses = [TipPose(frame=k, x_mm=float(k), y_mm=0.0, z_mm=-93.0) for k in range(2)]
    for k, pose in enumerate(poses):
        writer.write(TIP.key(), encode(pose), 1_000_000_000 + k * 60_000_000_000)
    writer.close()
    tips = bus.fifo(TIP)
    arrivals = []

    def receive() -> None:
        for _ in poses:
            arrivals.append((tips.recv(20), time.monotonic()))

    receiver = threading.Thread(target=receive)
    receiver.start()
    bus.declare_alive()  # the test's session stands in for the agent replay waits for
    replay = services(run_replay, settings_for(ReplaySettings, bus_config, file=path, speed=600.0,
                                               wait_for=["agent"]))
    replay.thread.join(20)
    receiver.join(20)
    assert not replay.thread.is_alive(), "the replay kept the recorded minute"
    assert replay.stop() == 0
    assert [pose for pose, _ in arrivals] == poses
    assert arrivals[1][1] - arrivals[0][1] >= 0.09  # 60 s / 600, not as fast as possible


def _poses(path: Path, count: int, gap_ns: int) -> list[TipPose]:
    """A finished recording of ``count`` tip poses ``gap_ns`` apart; returns them."""
    from shared.codec import encode
    from shared.recording import RecordingWriter

    writer = RecordingWriter(path)
    poses = [TipPose(frame=k, x_mm=float(k), y_mm=0.0, z_mm=-93.0) for k in range(count)]
    for k, pose in enumerate(poses):
        writer.write(TIP.key(), encode(pose), 1_000_000_000 + k * gap_ns)
    writer.close()
    return poses


def test_replay_sends_what_its_first_pass_counted_in_file_order(services, bus: Bus, bus_config, tmp_path, caplog):
    """The file is read twice, once to count and once to publish, with one rule: what goes out, and
    what the logs say, is what the messages held in memory gave."""
    from shared.channels import FifoChannel
    from shared.codec import encode
    from shared.recording import RecordingWriter
    from shared.topics import POLICY

    path = tmp_path / "mixed.mcap"
    writer, expected = RecordingWriter(path), []
    for frame in range(40):
        payload = encode(TipPose(frame=frame, x_mm=float(frame), y_mm=0.0, z_mm=-93.0))
        writer.write(TIP.key(), payload, 1_000 * frame)
        expected.append((TIP.key(), payload))
        if frame == 10:
            writer.write(POLICY.key(), encode(_announcement()), 1_000 * frame + 1)
        if frame in (20, 30):
            writer.write(TIP.key(), b"\xa3ax\x00", 1_000 * frame + 1)  # CBOR: no receiver takes it
    writer.close()
    received: FifoChannel = FifoChannel()
    subscriber = bus.subscribe_raw("softarm/arm0/**", received)
    bus.declare_alive()  # the test's session stands in for the agent replay waits for
    with caplog.at_level(logging.INFO, logger="services.replay.service"):
        replay = services(run_replay, settings_for(ReplaySettings, bus_config, file=path, speed=0,
                                                   wait_for=["agent"]))
        got = []
        while len(got) < len(expected) and (item := received.get(5)) is not None:
            got.append(item[:2])
        assert replay.stop() == 0
    assert got == expected
    assert received.get(0.2) is None  # neither the announcement nor the CBOR payloads
    subscriber.undeclare()
    assert [r.getMessage() for r in caplog.records if r.name == "services.replay.service"] == [
        "1 policy announcement(s) not replayed: they would switch a running agent's policy "
        "(--keys 'softarm/*/trainer/policy' replays them)",
        "softarm/arm0/mocap/tip: 2 message(s) are not valid TipPose messages (damaged payloads?); not replayed",
        f"replaying 40 messages on 1 keys from {path} at speed 0",
        "replayed 40 messages"]


def test_a_stop_while_replay_waits_for_a_message_ends_it(services, bus: Bus, bus_config, tmp_path, caplog):
    path = tmp_path / "paced.mcap"
    poses = _poses(path, 3, 60_000_000_000)  # a minute apart
    tips = bus.fifo(TIP)
    bus.declare_alive()
    with caplog.at_level(logging.INFO, logger="services.replay.service"):
        replay = services(run_replay, settings_for(ReplaySettings, bus_config, file=path, speed=1.0,
                                                   wait_for=["agent"]))
        assert tips.recv(20) == poses[0]
        asked = time.monotonic()
        assert replay.stop(5) == 0
    assert time.monotonic() - asked < 2, "the replay kept waiting for its next message"
    assert tips.recv(0.2) is None
    assert "stopped after 1 messages" in [r.getMessage() for r in caplog.records]


def test_a_stop_during_a_replay_at_full_speed_ends_it(bus_config, tmp_path, monkeypatch):
    """At speed 0 nothing waits: the stop is seen at the next message the reader hands over."""
    from shared.bus import RawPublisher

    path = tmp_path / "fast.mcap"
    _poses(path, 300, 1_000)
    stop, sent, put = threading.Event(), [], RawPublisher.put

    def put_then_stop(self, payload: bytes, encoding: str) -> None:
        put(self, payload, encoding)
        sent.append(TipPose.model_validate_json(payload).frame)
        if len(sent) == 5:
            stop.set()

    monkeypatch.setattr(RawPublisher, "put", put_then_stop)
    assert run_replay(settings_for(ReplaySettings, bus_config, file=path, speed=0), stop) == 0
    assert sent == list(range(5))


def test_an_error_of_publishing_is_raised_not_read_as_damage(bus_config, tmp_path, monkeypatch):
    """A ValueError inside a chunk is what damaged bytes make the reader's parser raise; one raised
    while publishing during the second pass is not taken for that: it ends the replay."""
    from shared.bus import RawPublisher

    path = tmp_path / "poses.mcap"
    _poses(path, 300, 1_000)
    sent = []

    def put_fails_third(self, payload: bytes, encoding: str) -> None:
        if len(sent) == 2:
            raise ValueError("the third message")
        sent.append(payload)

    monkeypatch.setattr(RawPublisher, "put", put_fails_third)
    with pytest.raises(ValueError, match="the third message"):
        run_replay(settings_for(ReplaySettings, bus_config, file=path, speed=0), threading.Event())
    assert len(sent) == 2


def test_keys_that_share_a_model_get_a_channel_each(services, bus: Bus, bus_config, tmp_path):
    """Every service's error key carries a ServiceError: each is its own channel, with its own messages."""
    from shared.messages import ServiceError
    from shared.topics import ERRORS

    out = tmp_path / "errors.mcap"
    recorder = services(run_recorder, settings_for(RecorderSettings, bus_config, out=out), "recorder")
    bus.wait_alive(["recorder"], 30)
    with Bus(bus_config, "replay") as other:
        plant, solver = other.publisher(ERRORS["plant"]), other.publisher(ERRORS["solver"])
        assert plant.wait_for_subscribers(5) and solver.wait_for_subscribers(5)
        for k in range(2):
            plant.put(ServiceError(service="plant", key="softarm/arm0/plant/command", kind="input", message=f"p{k}"))
            solver.put(ServiceError(service="solver", key="softarm/arm0/solver/solve", kind="input", message=f"s{k}"))
        assert wait_recorded(bus, 4) == {"softarm/arm0/plant/error": 2, "softarm/arm0/solver/error": 2}
    recorder.stop()
    recording = read_recording(out)
    assert summarize(recording)["per_key"] == {"softarm/arm0/plant/error": 2, "softarm/arm0/solver/error": 2}
    for message in recording.messages:
        assert ServiceError.model_validate_json(message.data).service == message.key.split("/")[2]
        assert message.schema == "ServiceError"


def test_a_stopping_recorder_writes_what_it_had_received(services, bus: Bus, bus_config, tmp_path, monkeypatch):
    """Messages still queued when the stop request comes are written before the file is finished."""
    from services.recorder import service as recorder_service

    inboxes, write = [], recorder_service.Recorder.write

    class Inbox(recorder_service.FifoChannel):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            inboxes.append(self)

    def slow_write(self, item) -> None:  # a busy disk: the queue fills faster than it drains
        time.sleep(0.05)
        write(self, item)

    monkeypatch.setattr(recorder_service, "FifoChannel", Inbox)
    monkeypatch.setattr(recorder_service.Recorder, "write", slow_write)
    out = tmp_path / "queued.mcap"
    recorder = services(run_recorder, settings_for(RecorderSettings, bus_config, out=out), "recorder")
    bus.wait_alive(["recorder"], 30)
    tips = bus.publisher(TIP, express=False)
    assert tips.wait_for_subscribers(5)
    for frame in range(40):
        tips.put(TipPose(frame=frame, x_mm=0.0, y_mm=0.0, z_mm=-93.0))
    deadline = time.monotonic() + 10
    while inboxes[0].received < 40:
        assert time.monotonic() < deadline, f"the recorder received {inboxes[0].received} of 40 poses"
        time.sleep(0.01)
    assert recorder.stop() == 0
    recording = read_recording(out)
    assert recording.complete
    assert [TipPose.model_validate_json(m.data).frame for m in recording.messages] == list(range(40))


def _damaged_poses(path: Path) -> Path:
    """A finished recording of 300 tip poses with 400 bytes of seeded noise in its middle."""
    import random

    from shared.codec import encode
    from shared.recording import RecordingWriter

    writer = RecordingWriter(path)  # chunks of 32 KiB, as the recorder's: the noise falls inside one
    for frame in range(300):
        writer.write(TIP.key(), encode(TipPose(frame=frame, x_mm=0.0, y_mm=0.0, z_mm=-93.0)), 1_000 * frame)
    writer.close()
    data = bytearray(path.read_bytes())
    data[len(data) // 2:len(data) // 2 + 400] = random.Random(0).randbytes(400)
    path.write_bytes(bytes(data))
    return path


def test_replay_refuses_a_damaged_recording(tmp_path):
    path = _damaged_poses(tmp_path / "damaged.mcap")
    with pytest.raises(EtdeepcError, match=f"{path}: damaged MCAP data at byte ~[0-9]+: .*not replayed"):
        run_replay(ReplaySettings(file=path), threading.Event())
    done = subprocess.run([sys.executable, "-m", "services.replay", "--file", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "damaged MCAP data at byte ~" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr
    with pytest.raises(EtdeepcError, match=f"{tmp_path}: is a directory"):
        run_replay(ReplaySettings(file=tmp_path), threading.Event())
