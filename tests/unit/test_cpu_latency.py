"""The CPU wake-up latency request: what it writes, that it is withdrawn, and its errors."""

from __future__ import annotations

import logging
import os
import signal
import struct
import threading

import pytest

from services import cpu_latency
from services.cpu_latency import CpuLatencyError, cpu_latency_request
from services.shell import ServiceSettings, main


def open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def test_the_request_is_written_and_held_only_inside_the_block(tmp_path):
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    before = open_fds()
    with cpu_latency_request(7, device):
        assert struct.unpack("=i", device.read_bytes()) == (7,)
        assert len(open_fds() - before) == 1  # the file stays open: closing it withdraws the request
    assert open_fds() == before


def test_no_request_touches_nothing(tmp_path):
    with cpu_latency_request(None, tmp_path / "absent"):
        pass
    assert not (tmp_path / "absent").exists()


def test_an_unwritable_device_is_a_clear_error(tmp_path):
    with pytest.raises(CpuLatencyError, match="absent.*No such file"), cpu_latency_request(0, tmp_path / "absent"):
        pass
    with pytest.raises(CpuLatencyError, match=">= 0"), cpu_latency_request(-1, tmp_path / "absent"):
        pass


class _Settings(ServiceSettings):
    pass


@pytest.fixture
def keep_signal_handlers():
    """``main`` installs its stop handlers; the test process gets its own back afterwards."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


def test_a_service_holds_the_request_while_it_runs(tmp_path, monkeypatch, keep_signal_handlers):
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    monkeypatch.setattr(cpu_latency, "DEVICE", device)
    seen: list[bytes] = []

    def run(settings: _Settings, stop: threading.Event) -> int:
        seen.append(device.read_bytes())
        return 0

    assert main(_Settings, run, ["--cpu-latency-us", "0"]) == 0
    assert seen == [struct.pack("=i", 0)]


def test_a_service_that_cannot_make_the_request_exits_naming_the_device(tmp_path, monkeypatch, caplog, capfd,
                                                                        keep_signal_handlers):
    monkeypatch.setattr(cpu_latency, "DEVICE", tmp_path / "absent")
    with caplog.at_level(logging.ERROR):
        assert main(_Settings, lambda settings, stop: 0, ["--cpu-latency-us", "0"]) == 2
    assert "absent" in caplog.text
    capfd.readouterr()
    assert main(_Settings, lambda settings, stop: 0, ["--cpu-latency-us", "-3"]) == 2
    assert "invalid settings" in capfd.readouterr().err  # rejected by the settings, before any device
