"""Replay: re-publish an MCAP recording on its keys, so any service can run against it.

Pacing follows the recorded receive times divided by ``speed`` (1 = real time, 10 = ten times
faster, 0 = as fast as possible, never dropping). Payloads go out byte for byte with their
recorded encoding. ``keys`` selects what to replay (e.g. only ``softarm/arm0/mocap/tip``); by
default every known key but ``trainer/policy``, whose announcements would switch a running
agent's policy, so they go out only when ``keys`` names them. ``wait_for`` names the services
to wait for (liveliness) before the first message. A damaged recording is refused (services
driven by it would act on damaged or missing messages); an unfinished one (recorder killed) is
replayed as far as it goes.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from pathlib import Path
from typing import NamedTuple

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from services.shell import ServiceSettings, declare_ready
from shared.bus import open_bus
from shared.codec import MessageError, decode, encoding_of
from shared.errors import EtdeepcError
from shared.limits import WaitSeconds
from shared.recording_read import RecordedMessage, read_recording
from shared.topics import POLICY, ROOT, ServiceName, UnknownKeyError, key_matches, model_for_key, topic_for_key

log = logging.getLogger(__name__)

MIN_SPEED = 1e-3  # slower than this, a recording of minutes would take weeks (and the waits overflow)


class ReplaySettings(ServiceSettings):
    """Settings of the replay service (env prefix ETDEEPC_REPLAY_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_REPLAY_", cli_prog_name="python -m services.replay")

    file: Path = Field(description="MCAP recording to replay")
    speed: float = Field(1.0, ge=0, le=1e6, description="1 = real time, >1 faster, 0 = as fast as possible "
                                                         f"(else at least {MIN_SPEED:g})")
    keys: list[str] = Field([], description="key expressions to replay ([]: every known key but trainer/policy)")
    wait_for: list[ServiceName] = Field([], description="services whose liveliness tokens must be present first")
    peer_timeout_s: WaitSeconds = Field(60.0, description="how long to wait for `wait_for`, s")

    @field_validator("speed")
    @classmethod
    def _not_nearly_still(cls, value: float) -> float:
        if 0 < value < MIN_SPEED:
            raise ValueError(f"0 (as fast as possible) or at least {MIN_SPEED:g} (1000 times slower than recorded)")
        return value


class Selection(NamedTuple):
    """What of a recording is replayed, and what is not."""

    messages: list[RecordedMessage]  # to replay, in file order
    unknown: set[str]  # keys without a model
    held: int  # policy announcements held back
    undecodable: dict[str, int]  # per key, payloads that are not a valid message of the key's model


def selected(messages: list[RecordedMessage], patterns: list[str]) -> Selection:
    """The messages on known keys matching ``patterns`` (with none, on every known key but
    :data:`POLICY`'s) whose payloads are valid messages of their key's model (strictly, as the
    recorder checked them), and what was left out."""
    unknown: set[str] = set()
    keep, held, undecodable = [], 0, collections.Counter()
    for message in messages:
        if patterns and not any(key_matches(p, message.key) for p in patterns):
            continue
        try:
            topic = topic_for_key(message.key)
        except UnknownKeyError:
            unknown.add(message.key)
            continue
        if not patterns and topic is POLICY:
            held += 1
            continue
        try:
            decode(topic.model, message.data, message.key, message.encoding, strict=True)
        except MessageError:
            undecodable[message.key] += 1
            continue
        keep.append(message)
    return Selection(keep, unknown, held, dict(undecodable))


def run(settings: ReplaySettings, stop: threading.Event) -> int:
    """Publish the recording once, paced, then exit."""
    recording = read_recording(settings.file)
    if recording.damage:
        more = f" (and {len(recording.damage) - 1} more damaged places)" if len(recording.damage) > 1 else ""
        raise EtdeepcError(f"{settings.file}: damaged MCAP data at {recording.damage[0]}{more}; not replayed "
                           "(`etdeepc mcap summary` says what is readable)")
    messages, unknown, held, undecodable = selected(recording.messages, settings.keys)
    if not messages:
        wanted = f"matches {settings.keys}" if settings.keys else f"is not {POLICY.path}"
        raise EtdeepcError(f"{settings.file}: none of its {len(recording.messages)} messages is on a key that "
                           f"{wanted} and has a model, and whose payload is valid")
    if held:
        log.info("%d policy announcement(s) not replayed: they would switch a running agent's policy "
                 "(--keys '%s/*/%s' replays them)", held, ROOT, POLICY.path)
    for key in sorted(unknown):
        log.warning("%s: no model is bound to this key; its messages are not replayed", key)
    for key, count in sorted(undecodable.items()):
        log.warning("%s: %d message(s) are not valid %s messages (damaged payloads?); not replayed", key, count,
                    model_for_key(key).__name__)
    if not recording.finished:
        log.warning("%s is unfinished (recorder killed?): replaying the %d readable messages", settings.file,
                    len(recording.messages))
    with open_bus(settings, "replay") as bus:
        publishers = {key: bus.raw_publisher(key) for key in dict.fromkeys(m.key for m in messages)}
        declare_ready(bus, settings)
        if settings.wait_for:
            if not bus.wait_alive(settings.wait_for, settings.peer_timeout_s, stop):
                return 0
            for key, publisher in publishers.items():  # the awaited services subscribe; let the routes settle
                if not publisher.wait_for_subscribers(2.0):
                    log.warning("%s: no subscriber yet; its messages may go nowhere", key)
        log.info("replaying %d messages on %d keys from %s at speed %g", len(messages), len(publishers),
                 settings.file, settings.speed)
        start, first = time.monotonic(), messages[0].log_time_ns
        for sent, message in enumerate(messages):
            if settings.speed > 0:
                delay = start + (message.log_time_ns - first) / 1e9 / settings.speed - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    log.info("stopped after %d messages", sent)
                    return 0
            elif stop.is_set():
                return 0
            encoding = message.encoding or encoding_of(model_for_key(message.key))
            publishers[message.key].put(message.data, encoding)
        log.info("replayed %d messages", len(messages))
    return 0
