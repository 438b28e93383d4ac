"""`etdeepc bench recorder`: sustained write rate of the recorder process, and messages lost.

An embedded router on loopback, the recorder as its own process, and this process publishing
``messages`` tip poses as fast as it can (reliable, blocking congestion control: the publisher
slows down instead of the network dropping). The rate is messages over the time from the first
publication until the recorder reports it has written them all (``recorder/status``); then the
recorder is stopped with SIGTERM and the file is read back: every frame number must be there once.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from services.cli.processes import ProcessGroup
from shared.bus_router import open_local_router
from shared.messages import StatusRequest, TipPose
from shared.recording_read import read_recording
from shared.topics import RECORDER_STATUS, TIP


def bench_recorder(messages: int = 100_000, timeout_s: float = 120.0) -> dict:
    """Publish ``messages`` poses through the router into the recorder; rate and loss."""
    with tempfile.TemporaryDirectory(prefix="etdeepc-bench-") as tmp:
        out = Path(tmp) / "bench.mcap"
        router, endpoint = open_local_router()
        with router, ProcessGroup(Path(tmp) / "logs", stop_order=["recorder"]) as group:
            group.start("recorder", "services.recorder", ["--connect", endpoint, "--out", str(out),
                                                          "--log-level", "WARNING"])
            router.wait_alive(["recorder"], 60)
            status = router.client(RECORDER_STATUS, 5)
            publisher = router.publisher(TIP, express=False, block=True)
            publisher.wait_for_subscribers(10)
            payloads = [TipPose(frame=k, x_mm=1e-3 * k, y_mm=0.0, z_mm=0.0) for k in range(messages)]
            start = time.perf_counter()
            for pose in payloads:
                publisher.put(pose)
            published_s = time.perf_counter() - start
            written = 0
            while written < messages and time.perf_counter() - start < timeout_s:
                written = status.call(StatusRequest()).messages
                if written < messages:
                    time.sleep(0.005)
            elapsed_s = time.perf_counter() - start
            group.stop_all()
        recording = read_recording(out)
        frames = {TipPose.model_validate_json(m.data).frame for m in recording.messages}
        size = out.stat().st_size
    return {"messages": messages, "written": len(recording.messages), "lost": messages - len(frames),
            "duplicates": len(recording.messages) - len(frames), "rate_msgs_per_s": written / elapsed_s,
            "publish_rate_msgs_per_s": messages / published_s, "duration_s": elapsed_s,
            "file_complete": recording.complete, "file_bytes": size}
