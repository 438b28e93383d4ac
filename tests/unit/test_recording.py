"""MCAP recordings: written and read back, unfinished and damaged files, episodes rebuilt with the same metrics."""

from __future__ import annotations

import io
import json
import random
from dataclasses import replace

import numpy as np
import pytest

from shared.arm.twin import SimArm
from shared.codec import encode
from shared.episode import run_episode
from shared.errors import EtdeepcError
from shared.messages import ArmState, EpisodeSummary, TipPose
from shared.recorded_episode import episodes_in, rebuild_episode
from shared.recording import RecordingWriter, Tally, summarize
from shared.recording_read import MAGIC, read_recording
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


def test_an_error_of_the_keep_callback_comes_out_as_it_is_never_as_damage(tmp_path):
    path = tmp_path / "r.mcap"
    writer = RecordingWriter(path)
    for k in range(5):
        writer.write(TIP.key(), encode(TipPose(frame=k, x_mm=0.0, y_mm=0.0, z_mm=-93.0)), 1_000 + k)
    writer.close()
    seen = []

    def keep(message) -> None:
        seen.append(message)
        if len(seen) == 3:  # a ValueError is also what garbage makes mcap raise
            raise ValueError("the caller's own error") from KeyError("its cause")

    with pytest.raises(ValueError, match="the caller's own error") as raised:
        read_recording(path, keep)
    assert len(seen) == 3, "the read ends at the error"
    assert isinstance(raised.value.__cause__, KeyError), "with its own cause"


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


STEPS = 40


@pytest.fixture(scope="module")
def episode_bytes(tmp_path_factory, controller, params) -> bytes:
    """A finished recording of a real 40-step episode (decisions, commands' poses, its summary) in
    chunks of 2 KiB, as the recorder writes one; returns the file's bytes."""
    reference = circle(params, STEPS)
    decisions = []
    log = run_episode(SimArm(params, seed=3), controller.loop(), ThresholdPolicy(0.3), reference, rho=1.0, seed=3,
                      on_step=lambda t, outcome: decisions.append(decision(outcome, t, 5, "threshold:0.3",
                                                                           reference[t])))
    path = tmp_path_factory.mktemp("episode") / "e.mcap"
    writer = RecordingWriter(path, chunk_size_bytes=2048, metadata={"arm_id": "arm0"})
    for t, (message, y) in enumerate(zip(decisions, log.y_mm, strict=True)):
        writer.write(DECISION.key(), encode(message), 10 * t)
        writer.write(TIP.key(), encode(TipPose(episode=5, step=t, x_mm=y[0], y_mm=y[1], z_mm=y[2])), 10 * t + 1)
        writer.write(STATE.key(), encode(ArmState(step=t, motor_steps=tuple(message.motor_steps))), 10 * t + 2)
    metrics = log.metrics()
    writer.write(EPISODE.key(), encode(EpisodeSummary(
        episode=5, policy="threshold:0.3", reference="circle", seed=3, rho=1.0, clock="lockstep", steps=STEPS,
        rmse_mm=metrics["rmse_mm"], rmse_full_mm=metrics["rmse_full_mm"], trigger_rate=metrics["trigger_rate"],
        decision_time_s=metrics["decision_time_s"], return_=metrics["return"], solves=metrics["solves"],
        solve_failures=0, wall_time_s=0.1)), 10 * STEPS)
    writer.close()
    return path.read_bytes()


def _noise(data: bytes, seed: int, *, block: int = 0, scattered: int = 0, cut: bool = False) -> bytes:
    """``data`` with a block of ``block`` random bytes, ``scattered`` single random bytes, or cut at a
    random place (all after the magic), drawn from ``seed``."""
    rng = random.Random(seed)
    out = bytearray(data)
    if block:
        at = rng.randrange(len(MAGIC), len(out) - block)
        out[at:at + block] = rng.randbytes(block)
    for _ in range(scattered):
        out[rng.randrange(len(MAGIC), len(out))] = rng.randrange(256)
    return bytes(out[:rng.randrange(len(MAGIC), len(out))] if cut else out)


def _chunk_offsets(data: bytes) -> list[int]:
    from mcap.reader import make_reader

    return sorted(c.chunk_start_offset for c in make_reader(io.BytesIO(data)).get_summary().chunk_indexes)


def test_damage_never_raises_and_never_passes_for_complete(tmp_path, episode_bytes):
    """Seeded noise of every kind (blocks, scattered bytes, cuts): the reader keeps what it can, every
    message it calls intact was written so (a chunk that fails its CRC check marks its messages),
    and a recording is complete only when every message came back as written."""
    written = read_recording(_write(tmp_path / "whole.mcap", episode_bytes)).messages
    assert all(message.intact for message in written)
    altered = 0
    for seed in range(80):
        kind = ({"block": 400}, {"scattered": 5}, {"scattered": 1}, {"cut": True})[seed % 4]
        path = _write(tmp_path / f"noise{seed}.mcap", _noise(episode_bytes, seed, **kind))
        recording = read_recording(path)
        summary = summarize(recording)
        tally = Tally()
        streamed = read_recording(path, tally.add)  # counted as read, not kept: the same summary
        assert not streamed.messages and summarize(streamed, tally) == summary, (seed, kind)
        assert list(tally.episodes) == episodes_in(recording), (seed, kind)
        if summary["complete"]:
            assert recording.messages == written, (seed, kind)
        assert all(message in written for message in recording.messages if message.intact), (seed, kind)
        unverified = [message for message in recording.messages if not message.intact]
        assert sum(summary["unverified"].values()) == len(unverified), (seed, kind)
        altered += sum(replace(message, intact=True) not in written for message in unverified)
        assert all(str(d).startswith("byte ~") for d in recording.damage)
    assert altered > 20  # the noise does reach message payloads, and those come back marked


def test_a_file_rebuilt_as_it_is_read_is_the_recording_rebuilt(tmp_path, episode_bytes):
    """On seeded noise of every kind: the same log, summary and counts of what is lacking, whether
    the messages are held (a recording) or not (a file, read twice)."""
    from shared.recorded_episode import rebuild

    rebuilt = 0
    for seed in range(40):
        kind = ({"block": 400}, {"scattered": 5}, {"scattered": 1}, {"cut": True})[seed % 4]
        path = _write(tmp_path / f"noise{seed}.mcap", _noise(episode_bytes, seed, **kind))
        recording = read_recording(path)
        try:
            held = rebuild(recording)
        except EtdeepcError as exc:
            with pytest.raises(EtdeepcError) as streamed_error:
                rebuild(path)
            assert str(streamed_error.value) == str(exc), (seed, kind)
            continue
        streamed = rebuild(path)
        assert streamed.read == len(recording.messages), (seed, kind)
        assert replace(streamed, log=None, read=0) == replace(held, log=None, read=0), (seed, kind)
        assert streamed.log.metrics() == held.log.metrics(), (seed, kind)
        np.testing.assert_array_equal(streamed.log.y_mm, held.log.y_mm)
        rebuilt += 1
    assert rebuilt > 20


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


def test_a_block_of_noise_is_named_and_what_it_cost_is_counted(tmp_path, episode_bytes):
    path = _write(tmp_path / "block.mcap", _noise(episode_bytes, 1, block=400))
    recording = read_recording(path)
    assert recording.finished and not recording.complete
    assert recording.damage and str(recording.damage[0]).startswith(f"byte ~{recording.damage[0].offset}: chunk")
    lost = sum(recording.missing().values())
    assert lost > 0 and len(recording.messages) + lost == 3 * STEPS + 1  # the file's statistics say what is gone


def test_a_broken_chunk_header_is_skipped_to_the_next_intact_chunk(tmp_path, episode_bytes):
    second = _chunk_offsets(episode_bytes)[1]
    data = bytearray(episode_bytes)
    data[second + 1:second + 9] = b"\xff" * 8  # the chunk's length: the records after it are out of step
    recording = read_recording(_write(tmp_path / "header.mcap", bytes(data)))
    assert [d.offset for d in recording.damage] == [second]
    assert "skipped" in recording.damage[0].what and "next intact chunk" in recording.damage[0].what
    last_tip = [m for m in recording.messages if m.key == TIP.key()][-1]
    assert TipPose.model_validate_json(last_tip.data).step == STEPS - 1  # the chunks after it are read
    assert sum(recording.missing().values()) == 3 * STEPS + 1 - len(recording.messages)


def test_a_damaged_payload_is_counted_and_the_episode_is_cut_short_there(tmp_path, episode_bytes):
    from shared.recorded_episode import rebuild

    at = episode_bytes.index(b'"episode":5,"step":12,"policy"')  # the decision of step 12
    data = bytearray(episode_bytes)
    data[at + len(b'"episode":5,"step":1')] = ord("x")  # "step":1x: not JSON; the MCAP framing is intact
    recording = read_recording(_write(tmp_path / "payload.mcap", bytes(data)))
    assert len(recording.messages) == 3 * STEPS + 1  # every message is read ...
    summary = summarize(recording)
    assert not summary["complete"] and summary["undecodable"] == {DECISION.key(): 1}  # ... and the bad one is named
    assert "fails its CRC check" in summary["damaged"][0]
    rebuilt = rebuild(recording)
    assert rebuilt.steps == 12 and rebuilt.missing == "decision" and not rebuilt.complete
    problems = " ".join(rebuilt.problems())
    assert "1 message does not decode" in problems and "cut short: step 12 has no decision" in problems
    assert "steps 0-11 of 40" in problems


def test_a_payload_altered_but_still_valid_is_marked_as_from_a_failing_chunk(tmp_path, episode_bytes):
    from shared.recorded_episode import rebuild

    pose = b'"episode":5,"step":12,"frame":0,"x_mm":'
    at = episode_bytes.index(pose)  # the tip pose of step 12
    data = bytearray(episode_bytes)
    digit = at + len(pose) + 1
    data[digit] = ord("1") if data[digit] != ord("1") else ord("2")  # another number: it still decodes
    recording = read_recording(_write(tmp_path / "value.mcap", bytes(data)))
    summary = summarize(recording)
    assert summary["undecodable"] == {} and not summary["complete"]
    suspect = [m for m in recording.messages if not m.intact]
    assert any(m.key == TIP.key() and TipPose.model_validate_json(m.data).step == 12 for m in suspect)
    assert sum(summary["unverified"].values()) == len(suspect)  # the chunk's messages, all of them
    rebuilt = rebuild(recording)
    assert rebuilt.complete and rebuilt.steps == STEPS  # the log is whole, but one of its values is not to be trusted
    assert any("come from chunks that fail their CRC check" in p for p in rebuilt.problems())


def test_a_cleanly_cut_file_is_unfinished_not_damaged(tmp_path, episode_bytes):
    from shared.recorded_episode import rebuild

    third = _chunk_offsets(episode_bytes)[2]
    recording = read_recording(_write(tmp_path / "cut.mcap", episode_bytes[:third + 500]))  # inside a chunk
    assert not recording.finished and recording.damage == [] and recording.missing() is None
    rebuilt = rebuild(recording)
    assert rebuilt.missing is None and rebuilt.summary is None and not rebuilt.complete
    assert rebuilt.steps == max(TipPose.model_validate_json(m.data).step for m in recording.messages
                                if m.key == TIP.key()) + 1
    assert rebuilt.problems() == [f"episode 5 has no summary: the file ends (recorder killed?) during the episode; "
                                  f"the log covers steps 0-{rebuilt.steps - 1}"]


def test_noise_after_the_magic_is_damage_not_an_unfinished_file(tmp_path):
    """A killed recorder's file holds a header and whole records; random bytes after the magic
    (whatever length their first record reads as) are damage."""
    for seed in range(40):
        rng = random.Random(seed)
        path = _write(tmp_path / f"noise{seed}.mcap", MAGIC + bytes(rng.randrange(256) for _ in range(5000)))
        recording = read_recording(path)
        assert recording.damage and not recording.messages, seed


def test_an_unknown_record_is_damage_wherever_it_lies_and_whatever_length_it_claims(tmp_path, episode_bytes):
    import struct

    third = _chunk_offsets(episode_bytes)[2]  # a record boundary
    before = len(read_recording(_write(tmp_path / "cut.mcap", episode_bytes[:third])).messages)
    tail = episode_bytes[:third] + b"\x77" + struct.pack("<Q", 2**40) + b"x" * 50  # not a killed writer's record
    recording = read_recording(_write(tmp_path / "tail.mcap", tail))
    assert [d.offset for d in recording.damage] == [third] and "unknown record type 0x77" in recording.damage[0].what
    assert len(recording.messages) == before
    inside = episode_bytes[:third] + b"\x77" + struct.pack("<Q", 10) + b"0123456789" + episode_bytes[third:]
    recording = read_recording(_write(tmp_path / "inside.mcap", inside))
    unknown = [d for d in recording.damage if "unknown record type 0x77" in d.what]
    assert [d.offset for d in unknown] == [third]  # (the summary after it no longer matches its offsets either)
    assert len(recording.messages) == 3 * STEPS + 1  # the chunks after it are read


def test_a_payload_that_decodes_only_with_coercion_is_undecodable_but_names_its_episode(tmp_path, episode_bytes):
    """As the recorder checks payloads (strictly), "episode": "5" is damage; the episode it names still counts."""
    messages = read_recording(_write(tmp_path / "whole.mcap", episode_bytes)).messages
    path = tmp_path / "coerced.mcap"
    writer = RecordingWriter(path)
    first = True
    for message in messages:
        data = message.data
        if message.key == DECISION.key() and first:
            data, first = data.replace(b'"episode":5,', b'"episode":"5",', 1), False
            assert data != message.data
        writer.write(message.key, data, message.log_time_ns)
    writer.close()
    tally = Tally()
    recording = read_recording(path, tally.add)
    assert summarize(recording, tally)["undecodable"] == {DECISION.key(): 1} and list(tally.episodes) == [5]


def test_a_directory_is_not_a_recording(tmp_path):
    with pytest.raises(EtdeepcError, match=f"{tmp_path}: is a directory"):
        read_recording(tmp_path)


def test_metadata_values_holding_json_are_shown_decoded(tmp_path):
    from shared.recording import decoded_metadata

    path = tmp_path / "m.mcap"
    RecordingWriter(path, metadata={"versions": json.dumps({"numpy": "2.4.6"}), "note": "[draft", "n": "3"}).close()
    assert decoded_metadata(read_recording(path)) == {"etdeepc": {"versions": {"numpy": "2.4.6"}, "note": "[draft",
                                                                  "n": "3"}}


def test_a_message_read_before_its_schema_record_gets_the_schemas_name(tmp_path):
    """Another writer may define a channel before its schema (here: schema id 1 comes after the first
    message); the reader names the schema of every message once the schema record is read."""
    from mcap.writer import Writer

    path = tmp_path / "late_schema.mcap"
    with path.open("wb") as handle:
        writer = Writer(handle, use_chunking=False, repeat_channels=False, repeat_schemas=False,
                        use_statistics=False, use_summary_offsets=False)
        writer.start()
        channel = writer.register_channel(TIP.key(), "json", 1, {"encoding": "application/json;TipPose"})
        writer.add_message(channel, 1, encode(TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0)), 1)
        writer.register_schema("TipPose", "jsonschema", b"{}")
        writer.add_message(channel, 2, encode(TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0)), 2)
        writer.finish()
    assert [m.schema for m in read_recording(path).messages] == ["TipPose", "TipPose"]


def test_a_finished_file_with_an_undecodable_payload_is_not_complete(tmp_path):
    path = tmp_path / "foreign.mcap"
    writer = RecordingWriter(path)  # another writer: it does not validate what it writes
    writer.write(TIP.key(), encode(TipPose(x_mm=0.0, y_mm=0.0, z_mm=-93.0)), 1)
    writer.write(TIP.key(), b'{"x_mm": "far"}', 2)
    writer.close()
    summary = summarize(read_recording(path))
    assert summary["finished"] and summary["damaged"] == [] and summary["undecodable"] == {TIP.key(): 1}
    assert not summary["complete"]
