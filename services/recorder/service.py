"""The recorder: everything under ``softarm/**`` into one MCAP file, one channel per key.

Samples queue in arrival order (FIFO) and are written by the main thread; the open chunk is
flushed every ``flush_interval_s`` so a killed recorder loses little, and SIGTERM drains the
queue and finishes the file (summary and footer). Messages on keys that no model describes are
not written: they are counted and reported once per key. Nor are payloads that are not a valid
message of their key's model (not JSON, of another model, not what the channel's JSON schema
describes): each is reported on ``recorder/error``, so the recording holds the report instead of
bytes its ``json`` channel cannot decode. ``recorder/status`` answers with counts.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from services.shell import ServiceSettings, declare_ready, make_dir, serve_in_thread
from shared.bus import Bus, Raw, Request, open_bus
from shared.bus_session import checked_key_expr
from shared.channels import FifoChannel
from shared.codec import MessageError, decode
from shared.errors import InputError
from shared.limits import WaitSeconds
from shared.messages import RecorderStatus, StatusRequest
from shared.provenance import git_revision, versions
from shared.recording import RecordingWriter
from shared.topics import ALL_KEYS, RECORDER_STATUS, UnknownKeyError, model_for_key

log = logging.getLogger(__name__)


def new_recording_in_runs() -> Path:
    """runs/recording-<UTC time>.mcap"""
    return Path("runs") / f"recording-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}.mcap"


class RecorderSettings(ServiceSettings):
    """Settings of the recorder service (env prefix ETDEEPC_RECORDER_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_RECORDER_", cli_prog_name="python -m services.recorder")

    out: Path = Field(default_factory=new_recording_in_runs,
                      description="MCAP file to write, a new one (runs/recording-<UTC time>.mcap unless given)")
    key_expr: str = Field(ALL_KEYS, description="what to record (a Zenoh key expression)")
    chunk_size_bytes: int = Field(32 * 1024, ge=1024, description="MCAP chunk size, bytes")
    flush_interval_s: WaitSeconds = Field(0.5, description="longest time a message waits before reaching the file, s")

    @field_validator("key_expr")
    @classmethod
    def _key_expr(cls, value: str) -> str:
        return checked_key_expr(value)


class Recorder:
    """Writer plus counters, shared by the write loop and the status thread."""

    def __init__(self, settings: RecorderSettings, bus: Bus) -> None:
        made_by = {"command": " ".join(["python -m services.recorder", *sys.argv[1:]]),
                   "git_revision": git_revision(), "versions": json.dumps(versions())}
        try:
            self.writer = RecordingWriter(settings.out, settings.chunk_size_bytes,
                                          {"arm_id": bus.arm_id, "key_expr": settings.key_expr, **made_by})
        except FileExistsError:  # since the check at start: another recorder on the same file
            raise InputError("out", f"{settings.out} exists; the recorder does not overwrite a recording") from None
        except OSError as exc:
            raise InputError("out", f"{settings.out}: cannot write it ({exc.strerror or exc})") from None
        self.bus = bus
        self.lock = threading.Lock()
        self.unknown = 0
        self.invalid = 0
        self._reported: set[str] = set()

    def write(self, item: Raw) -> None:
        """Write one sample; a key without a model is counted and reported once, an invalid payload
        is counted and reported each time."""
        key, payload, encoding, received_ns = item
        with self.lock:
            try:
                decode(model_for_key(key), payload, key, encoding, strict=True)
                self.writer.write(key, payload, received_ns)
            except UnknownKeyError as exc:
                self.unknown += 1
                if key not in self._reported:
                    self._reported.add(key)
                    self.bus.report(exc, key, "unknown_key")
            except MessageError as exc:
                self.invalid += 1
                self.bus.report(exc, key, "invalid_message")

    def status(self, request: Request[StatusRequest, RecorderStatus]) -> None:
        """Answer ``recorder/status``."""
        with self.lock:
            counts = dict(self.writer.counts)
        request.reply(RecorderStatus(path=str(self.writer.path), messages=sum(counts.values()), per_key=counts,
                                     unknown_keys=self.unknown))


def run(settings: RecorderSettings, stop: threading.Event) -> int:
    """Record until ``stop``, then drain the queue and finish the file (never over an existing one)."""
    if settings.out.suffix.lower() != ".mcap":
        raise InputError("out", f"{settings.out}: the file name must end in .mcap")
    if settings.out.exists():
        raise InputError("out", f"{settings.out} exists; the recorder does not overwrite a recording")
    make_dir(settings.out.parent, "out")
    with open_bus(settings, "recorder") as bus:
        inbox: FifoChannel[Raw] = FifoChannel()
        subscriber = bus.subscribe_raw(settings.key_expr, inbox)  # before the file: no stub if it fails
        recorder = Recorder(settings, bus)
        status_thread = serve_in_thread(bus.serve(RECORDER_STATUS), recorder.status, stop)
        declare_ready(bus, settings)
        log.info("recording %s to %s", settings.key_expr, settings.out)
        last_flush, lost = time.monotonic(), False
        try:
            while not stop.is_set():
                item = inbox.get(settings.flush_interval_s)
                if item is not None:
                    recorder.write(item)
                if time.monotonic() - last_flush >= settings.flush_interval_s:
                    with recorder.lock:
                        recorder.writer.flush()
                        if not lost and (lost := not recorder.writer.on_disk()):
                            log.error("%s was removed or replaced while recording: what is written from here "
                                      "on is lost", settings.out)
                    last_flush = time.monotonic()
        finally:
            stop.set()
            status_thread.join()
            subscriber.undeclare()
            while (item := inbox.get(0)) is not None:
                recorder.write(item)
            with recorder.lock:
                lost = lost or not recorder.writer.on_disk()
                recorder.writer.close()
            counted = sum(recorder.writer.counts.values())
            if lost:
                log.error("%s is not the file written: %d messages were recorded into a removed or replaced file",
                          settings.out, counted)
            else:
                log.info("recorded %d messages on %d keys to %s (%d on unknown keys, %d invalid not written)",
                         counted, len(recorder.writer.counts), settings.out, recorder.unknown, recorder.invalid)
    return 2 if lost else 0
