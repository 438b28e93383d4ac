"""The steal fraction of a benchmark's run, read from /proc/stat's aggregate line."""

from __future__ import annotations

import pytest

from services.cli.host_steal import cpu_times, steal_fraction

LINE = "cpu  {user} 10 {system} {idle} 5 0 3 {steal} 7 0\ncpu0 1 2 3 4 5 6 7 8 9 10\n"


def write(path, user, system, idle, steal):
    path.write_text(LINE.format(user=user, system=system, idle=idle, steal=steal))


def test_steal_is_the_share_of_ticks_since_the_start(tmp_path):
    stat = tmp_path / "stat"
    write(stat, 100, 50, 800, 20)
    start = cpu_times(stat)
    assert start == (20, 100 + 10 + 50 + 800 + 5 + 0 + 3 + 20)  # guest (7) is inside user: not added
    write(stat, 160, 70, 900, 40)  # 60 + 20 + 100 + 20 = 200 ticks more, 20 of them stolen
    assert steal_fraction(start, stat) == pytest.approx(20 / 200)


@pytest.mark.parametrize("text", ["", "intr 1 2 3\n", "cpu 1 2 3\n"])
def test_no_aggregate_line_means_no_fraction(tmp_path, text):
    stat = tmp_path / "stat"
    stat.write_text(text)
    assert cpu_times(stat) is None and steal_fraction((0, 0), stat) is None


def test_no_file_or_no_time_passed_means_no_fraction(tmp_path):
    assert cpu_times(tmp_path / "missing") is None
    stat = tmp_path / "stat"
    write(stat, 100, 50, 800, 20)
    assert steal_fraction(cpu_times(stat), stat) is None and steal_fraction(None, stat) is None
