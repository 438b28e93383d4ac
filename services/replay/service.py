"""Replay: re-publish an MCAP recording on its keys, so any service can run against it.

Pacing follows the recorded receive times divided by ``speed`` (1 = real time, 10 = ten times
faster, 0 = as fast as possible, never dropping). Payloads go out byte for byte with their
recorded encoding. ``keys`` selects what to replay (e.g. only ``softarm/arm0/mocap/tip``); by
default every known key but ``trainer/policy``, whose announcements would switch a running
agent's policy, so they go out only when ``keys`` names them. ``wait_for`` names the services
to wait for (liveliness) before the first message. A damaged recording is refused (services
driven by it would act on damaged or missing messages); an unfinished one (recorder killed) is
replayed as far as it goes.

No message of the file is held: a first pass checks it and counts what is replayed, a second
publishes that, both by :class:`services.replay.selection.Selection`'s rule. Replay needs about
the file's size in memory beyond the interpreter's.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from services.replay.selection import Selection
from services.shell import ServiceSettings, declare_ready
from shared.bus import RawPublisher, open_bus
from shared.codec import encoding_of
from shared.errors import EtdeepcError
from shared.limits import WaitSeconds
from shared.recording_read import RecordedMessage, read_recording
from shared.topics import POLICY, ROOT, ServiceName, model_for_key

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


class _HaltError(Exception):
    """Raised from inside the reader's callback to end the second pass early (the reader lets a
    callback's errors through as they are)."""


class _Player:
    """The second pass: each message of a fresh :class:`Selection` published at its recorded time
    divided by ``speed``, as :meth:`add` is given them in file order (the reader's ``keep``).

    Args:
        patterns: the first pass's key patterns.
        publishers: one per key the first pass counted.
        total: messages the first pass counted; the read ends once they are out.
        speed: recorded time per replayed time (0: as fast as possible).
        stop: set, it ends the read at the next message, or during a wait for one.

    Attributes:
        sent: messages published.
        stopped: the read ended because ``stop`` was set.
    """

    def __init__(self, patterns: list[str], publishers: dict[str, RawPublisher], total: int, speed: float,
                 stop: threading.Event) -> None:
        self.selection = Selection(patterns)
        self.publishers, self.total, self.speed, self.stop = publishers, total, speed, stop
        self.sent = 0
        self.start = 0.0  # monotonic time the first message went out, s
        self.stopped = False

    def add(self, message: RecordedMessage) -> None:
        """Publish ``message`` if it is replayed, once its time has come; raises :class:`_HaltError` to end the read."""
        if self.stop.is_set():
            self._halt()
        if not self.selection.add(message):
            return
        if self.sent == 0:
            self.start = time.monotonic()
        if self.speed > 0:
            delay = self.start + (message.log_time_ns - self.selection.first_ns) / 1e9 / self.speed - time.monotonic()
            if delay > 0 and self.stop.wait(delay):
                self._halt()
        if (publisher := self.publishers.get(message.key)) is None:  # the file was replaced meanwhile
            raise EtdeepcError(f"{message.key}: not in the recording when it was checked; it changed since")
        publisher.put(message.data, message.encoding or encoding_of(model_for_key(message.key)))
        self.sent += 1
        if self.sent == self.total:
            raise _HaltError  # what follows holds nothing the first pass counted (more only if the file grew since)

    def _halt(self) -> None:
        self.stopped = True
        raise _HaltError


def _counted(settings: ReplaySettings) -> Selection:
    """The first pass: the file read without keeping its messages, what of it is replayed, and
    the warnings about the rest; raises :class:`EtdeepcError` for a damaged file or one with
    nothing to replay."""
    selection = Selection(settings.keys)
    recording = read_recording(settings.file, selection.add)
    if recording.damage:
        more = f" (and {len(recording.damage) - 1} more damaged places)" if len(recording.damage) > 1 else ""
        raise EtdeepcError(f"{settings.file}: damaged MCAP data at {recording.damage[0]}{more}; not replayed "
                           "(`etdeepc mcap summary` says what is readable)")
    if not selection.count:
        wanted = f"matches {settings.keys}" if settings.keys else f"is not {POLICY.path}"
        raise EtdeepcError(f"{settings.file}: none of its {selection.read} messages is on a key that "
                           f"{wanted} and has a model, and whose payload is valid")
    if selection.held:
        log.info("%d policy announcement(s) not replayed: they would switch a running agent's policy "
                 "(--keys '%s/*/%s' replays them)", selection.held, ROOT, POLICY.path)
    for key in sorted(selection.unknown):
        log.warning("%s: no model is bound to this key; its messages are not replayed", key)
    for key, count in sorted(selection.undecodable.items()):
        log.warning("%s: %d message(s) are not valid %s messages (damaged payloads?); not replayed", key, count,
                    model_for_key(key).__name__)
    if not recording.finished:
        log.warning("%s is unfinished (recorder killed?): replaying the %d readable messages", settings.file,
                    selection.read)
    return selection


def run(settings: ReplaySettings, stop: threading.Event) -> int:
    """Publish the recording once, paced, then exit.

    The file is read twice, keeping none of its messages: once to check it and count what is
    replayed, once to publish that.
    """
    selection = _counted(settings)
    with open_bus(settings, "replay") as bus:
        publishers = {key: bus.raw_publisher(key) for key in selection.keys}
        declare_ready(bus, settings)
        if settings.wait_for:
            if not bus.wait_alive(settings.wait_for, settings.peer_timeout_s, stop):
                return 0
            for key, publisher in publishers.items():  # the awaited services subscribe; let the routes settle
                if not publisher.wait_for_subscribers(2.0):
                    log.warning("%s: no subscriber yet; its messages may go nowhere", key)
        log.info("replaying %d messages on %d keys from %s at speed %g", selection.count, len(publishers),
                 settings.file, settings.speed)
        player = _Player(settings.keys, publishers, selection.count, settings.speed, stop)
        with contextlib.suppress(_HaltError):  # stopped, or done
            read_recording(settings.file, player.add)
        if player.stopped:
            log.info("stopped after %d messages", player.sent)
            return 0
        log.info("replayed %d messages", player.sent)
    return 0
