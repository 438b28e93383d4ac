"""MCAP recordings: written and read back, unfinished files, episodes rebuilt with the same metrics."""

from __future__ import annotations

import numpy as np
import pytest

from shared.arm.twin import SimArm
from shared.codec import encode
from shared.episode import run_episode
from shared.messages import ArmState, EpisodeSummary, TipPose
from shared.recorded_episode import rebuild_episode
from shared.recording import RecordingWriter, read_recording, summarize
from shared.references import circle
from shared.topics import DECISION, EPISODE, STATE, TIP, UnknownKeyError
from shared.trigger.policies import ThresholdPolicy
from shared.wire import decision


def test_write_and_read_back(tmp_path):
    path = tmp_path / "r.mcap"
    writer = RecordingWriter(path, metadata={"note": "unit"})
    poses = [TipPose(frame=k, x_mm=k * 0.5, y_mm=0.0, z_mm=-93.0) for k in range(100)]
    for k, pose in enumerate(poses):
        writer.write(TIP.key(), encode(pose), 1_000 + k)
    writer.write(STATE.key(), encode(ArmState(step=0, motor_steps=(1.0, 2.0, 3.0))), 2_000)
    with pytest.raises(UnknownKeyError):
        writer.write("softarm/arm0/plant/temperature", b"{}", 3_000)
    writer.close()
    recording = read_recording(path)
    assert recording.complete and recording.metadata["etdeepc"] == {"note": "unit"}
    assert [TipPose.model_validate_json(m.data) for m in recording.messages[:100]] == poses
    assert {m.schema for m in recording.messages} == {"TipPose", "ArmState"}
    assert summarize(recording)["per_key"] == {STATE.key(): 1, TIP.key(): 100}
    assert summarize(recording)["duration_s"] == pytest.approx(1e-6)


def test_an_unfinished_file_keeps_its_flushed_chunks(tmp_path):
    path = tmp_path / "cut.mcap"
    writer = RecordingWriter(path, chunk_size_bytes=1024)
    for k in range(300):
        writer.write(TIP.key(), encode(TipPose(frame=k, x_mm=0.0, y_mm=0.0, z_mm=-93.0)), k)
    writer.flush()
    flushed = path.stat().st_size
    writer.close()
    data = path.read_bytes()
    for cut in (flushed, flushed - 10, len(data) // 2):
        (tmp_path / "partial.mcap").write_bytes(data[:cut])
        partial = read_recording(tmp_path / "partial.mcap")
        assert not partial.complete
        frames = [TipPose.model_validate_json(m.data).frame for m in partial.messages]
        assert frames == list(range(len(frames)))
    assert len(read_recording(tmp_path / "partial.mcap").messages) > 100


def test_a_writer_killed_before_its_first_flush_leaves_a_readable_file(tmp_path):
    path = tmp_path / "early.mcap"
    writer = RecordingWriter(path, metadata={"note": "unit"})  # neither flushed nor closed: killed at once
    recording = read_recording(path)
    assert not recording.complete and recording.messages == [] and recording.metadata["etdeepc"] == {"note": "unit"}
    writer.close()


def test_a_recorded_episode_gives_the_same_metrics(tmp_path, controller, params):
    reference = circle(params, 30)
    messages = []

    def on_step(t, outcome):
        messages.append((DECISION.key(), encode(decision(outcome, t, 9, "threshold:0.3", reference[t]))))

    log = run_episode(SimArm(params, seed=2), controller.loop(), ThresholdPolicy(0.3), reference, rho=1.0, seed=2,
                      on_step=on_step)
    writer = RecordingWriter(tmp_path / "e.mcap")
    for t, ((key, payload), y) in enumerate(zip(messages, log.y_mm, strict=True)):
        writer.write(key, payload, 2 * t)
        writer.write(TIP.key(), encode(TipPose(episode=9, step=t, x_mm=y[0], y_mm=y[1], z_mm=y[2])), 2 * t + 1)
    metrics = log.metrics()
    summary = EpisodeSummary(episode=9, policy="threshold:0.3", reference="circle", seed=2, rho=1.0, clock="lockstep",
                             steps=30, rmse_mm=metrics["rmse_mm"], rmse_full_mm=metrics["rmse_full_mm"],
                             trigger_rate=metrics["trigger_rate"], decision_time_s=metrics["decision_time_s"],
                             return_=metrics["return"], solves=metrics["solves"], solve_failures=0, wall_time_s=0.1)
    writer.write(EPISODE.key(), encode(summary), 100)
    writer.close()
    rebuilt, found = rebuild_episode(read_recording(tmp_path / "e.mcap"))
    assert found == summary
    again = rebuilt.metrics()
    for key in ("rmse_mm", "rmse_full_mm", "trigger_rate", "return", "steps", "solves"):
        assert again[key] == metrics[key], key
    assert np.array_equal(np.array(rebuilt.commands), np.array(log.commands))
