"""The distributed benchmarks run end to end and report what they promise (speed is not asserted here)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from services.cli.host_steal import cpu_times
from shared.errors import EtdeepcError

ROOT = Path(__file__).resolve().parents[2]


def bench(*args: str) -> dict:
    done = subprocess.run([sys.executable, "-m", "services.cli.main", "-q", "bench", *args, "--json"], cwd=ROOT,
                          capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_bench_loop_reports_latency_percentiles():
    record = bench("loop", "--steps", "60", "--repeats", "2")
    assert {"p50_ms", "p99_ms", "steps"} <= set(record)
    assert record["steps"] == 2 * 40 and 0 < record["p50_ms"] <= record["p99_ms"]
    runs = record["runs"]
    assert len(runs) == 2 and all(0 < run["p50_ms"] <= run["p99_ms"] for run in runs)
    assert min(run["p50_ms"] for run in runs) <= record["p50_ms"] <= max(run["p50_ms"] for run in runs)
    assert record["trigger_rate"] == 1.0 and record["solve_failures"] == 0 and "git_revision" in record["provenance"]
    assert record["cpus"] == sorted(os.sched_getaffinity(0))
    assert record["solving_steps"]["steps"] == 80 and record["solving_steps"]["p50_ms"] == record["p50_ms"]
    assert record["skipping_steps"] == {"p50_ms": None, "p99_ms": None, "steps": 0}
    steal = record["host_steal_fraction"]  # None only where /proc/stat is not there to read
    assert (steal is None) == (cpu_times() is None) and (steal is None or 0 <= steal <= 1)
    floor = record["transport_floor"]
    assert floor["steps"] == 80 and 0 < floor["p50_ms"] <= floor["p99_ms"]
    assert all(run["floor_p50_ms"] > 0 and run["floor_pause_ms"] > 0 for run in runs)


def test_bench_loop_peer_mode_measures_its_floor_as_peers():
    record = bench("loop", "--steps", "40", "--mode", "peer")
    assert record["links"] == "tcp loopback, peers introduced by one router"
    assert record["steps"] == 20 and record["transport_floor"]["steps"] == 20 and record["solve_failures"] == 0


def test_a_floor_that_fails_leaves_the_loop_measured(monkeypatch, caplog):
    import services.cli.bench_loop as bench_loop

    def broken(*_args, **_kwargs):
        raise EtdeepcError("bench floor: no command for step 0 within 5 s")

    monkeypatch.setattr(bench_loop, "measure_floor", broken)
    record = bench_loop.bench_loop(steps=40)
    assert record["steps"] == 20 and 0 < record["p50_ms"] <= record["p99_ms"]
    assert record["transport_floor"] == {"p50_ms": None, "p99_ms": None, "steps": 0}
    assert record["runs"][0]["floor_p50_ms"] is None
    assert any("floor of this run was not measured" in r.getMessage() for r in caplog.records)


def test_bench_loop_splits_solving_and_skipping_steps():
    # A trigger that never proposes: only the supervisor solves, at t = 0, 25, 50 (plan used up
    # after N - 1 = 24 reuses); of the timed steps 20..59 that leaves 25 and 50.
    record = bench("loop", "--steps", "60", "--policy", "threshold:1000")
    assert (record["solving_steps"]["steps"], record["skipping_steps"]["steps"]) == (2, 38)
    assert all(record[kind]["p50_ms"] > 0 for kind in ("solving_steps", "skipping_steps"))


def test_bench_loop_names_a_bad_setting():
    for args, said in ((["--repeats", "0"], "repeats: must be at least 1, got 0"),
                       (["--steps", "20"], "steps: must exceed the 20 warm-up steps, got 20")):
        done = subprocess.run([sys.executable, "-m", "services.cli.main", "bench", "loop", *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and done.stderr.strip() == f"etdeepc: error: {said}", done.stderr


def test_bench_recorder_counts_every_message():
    record = bench("recorder", "--messages", "3000")
    assert (record["written"], record["lost"], record["duplicates"]) == (3000, 0, 0)
    assert record["file_complete"] and record["rate_msgs_per_s"] > 0
