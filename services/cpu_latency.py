"""A CPU wake-up latency request (Linux PM QoS, ``/dev/cpu_dma_latency``) held while a loop runs.

On an otherwise idle machine the CPUs sit in idle states between messages, and every message of
the loop wakes threads in several processes: the wake-ups add up to a good part of the round
trip. Writing a bound in microseconds to ``/dev/cpu_dma_latency`` makes the kernel's idle governor
choose only states that wake within it (0: stay in the polling state) for as long as the file
stays open; closing it, or the process ending, withdraws the request. The request is system-wide,
so one process holding it is enough. Idle CPUs then spin instead of sleeping, which costs power
(and, in a virtual machine, host CPU time). Writing needs root or a udev rule granting access.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
from collections.abc import Iterator
from pathlib import Path

from shared.errors import EtdeepcError

log = logging.getLogger(__name__)

DEVICE = Path("/dev/cpu_dma_latency")
CPU_LATENCY_HELP = ("hold a CPU wake-up latency request of this many µs while running (Linux PM QoS, "
                    "/dev/cpu_dma_latency; 0: idle CPUs poll; needs write access to the device); unset: none")


class CpuLatencyError(EtdeepcError):
    """The latency request could not be made (no such device, or no write access)."""


@contextlib.contextmanager
def cpu_latency_request(max_us: int | None, device: Path | None = None) -> Iterator[None]:
    """Hold a wake-up latency bound of ``max_us`` µs for the ``with`` block; ``None`` does nothing.

    ``device`` defaults to :data:`DEVICE`; raises :class:`CpuLatencyError` when it cannot be written.
    """
    if max_us is None:
        yield
        return
    device = DEVICE if device is None else device
    if max_us < 0:
        raise CpuLatencyError(f"cpu_latency_us must be >= 0 µs, got {max_us}")
    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError as exc:
        raise CpuLatencyError(f"cannot request a CPU wake-up latency of {max_us} µs: {device}: {exc.strerror} "
                              "(needs write access: root, or a udev rule for the device)") from None
    try:
        os.write(fd, struct.pack("=i", max_us))  # the device takes a native 32-bit integer
        log.info("holding a CPU wake-up latency request of %d µs (%s)", max_us, device)
        yield
    finally:
        os.close(fd)
