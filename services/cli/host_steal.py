"""How much CPU the hypervisor gave to other guests while a benchmark ran: steal time from /proc/stat.

On a virtual machine the host may run other guests' work on this machine's vCPUs; Linux counts
that time as *steal*. A benchmark that ran with a few percent of steal measured the host as much
as the code, so every ``etdeepc bench`` record carries the fraction over its run.
"""

from __future__ import annotations

from pathlib import Path

PROC_STAT = Path("/proc/stat")
STEAL_FIELD = 8  # user nice system idle iowait irq softirq steal guest guest_nice (1-based after "cpu")


def cpu_times(stat: Path = PROC_STAT) -> tuple[int, int] | None:
    """(steal, total) ticks of all CPUs so far; None where the file is missing or unreadable (not Linux)."""
    try:
        fields = stat.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if not fields or fields[0] != "cpu" or len(fields) <= STEAL_FIELD:
        return None
    # guest time is already counted in user (and guest_nice in nice): the total leaves it out
    ticks = [int(v) for v in fields[1:STEAL_FIELD + 1]]
    return ticks[STEAL_FIELD - 1], sum(ticks)


def steal_fraction(start: tuple[int, int] | None, stat: Path = PROC_STAT) -> float | None:
    """Share of all CPU ticks since ``start`` (from :func:`cpu_times`) that were stolen, in [0, 1];
    None when either reading is missing or no tick has passed."""
    end = cpu_times(stat)
    if start is None or end is None or end[1] <= start[1]:
        return None
    return (end[0] - start[0]) / (end[1] - start[1])
