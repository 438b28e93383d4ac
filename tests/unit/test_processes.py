"""Child processes are always stopped, even when stopping them is interrupted."""

import subprocess
import time

import pytest

from services.cli.processes import ProcessGroup, sigterm_as_interrupt

STUBBORN = ("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "print('ready', flush=True)\ntime.sleep(60)\n")


def start_ready(group: ProcessGroup, tmp_path, name: str) -> subprocess.Popen:
    (tmp_path / f"{name}.py").write_text(STUBBORN)
    child = group.start(name, name, [], cwd=tmp_path)
    deadline = time.monotonic() + 30
    while "ready" not in (tmp_path / "logs" / f"{name}.log").read_text():
        assert child.poll() is None and time.monotonic() < deadline, f"{name} did not start"
        time.sleep(0.01)
    return child


def test_an_interrupted_stop_still_ends_the_child(tmp_path, monkeypatch):
    group = ProcessGroup(tmp_path / "logs", grace_s=30)
    child = start_ready(group, tmp_path, "stubborn")
    real_wait, calls = subprocess.Popen.wait, []

    def interrupted_once(self, timeout=None):
        calls.append(timeout)
        if len(calls) == 1:
            raise KeyboardInterrupt  # a second Ctrl-C while the group waits out the grace period
        return real_wait(self, timeout)

    monkeypatch.setattr(subprocess.Popen, "wait", interrupted_once)
    with pytest.raises(KeyboardInterrupt):
        group.stop_all()
    assert child.poll() is not None and group.children == {}


def test_an_interrupted_stop_kills_every_child_left(tmp_path, monkeypatch):
    group = ProcessGroup(tmp_path / "logs", grace_s=30)
    children = [start_ready(group, tmp_path, name) for name in ("first", "second", "third")]
    real_wait = subprocess.Popen.wait

    def interrupted(self, timeout=None):
        if timeout == 30:
            raise KeyboardInterrupt  # the second Ctrl-C, while the first child has its grace
        return real_wait(self, timeout)

    monkeypatch.setattr(subprocess.Popen, "wait", interrupted)
    with pytest.raises(KeyboardInterrupt):
        group.stop_all()
    assert all(child.poll() is not None for child in children) and group.children == {}


def test_the_stop_order_holds_when_the_group_is_left_by_an_error(tmp_path, monkeypatch):
    stopped: list[str] = []
    real_stop = ProcessGroup.stop

    def recording_stop(self, name):
        stopped.append(name)
        return real_stop(self, name)

    monkeypatch.setattr(ProcessGroup, "stop", recording_stop)
    (tmp_path / "idle.py").write_text("import time\ntime.sleep(60)\n")
    with pytest.raises(RuntimeError), ProcessGroup(tmp_path / "logs", stop_order=["agent", "recorder"]) as group:
        for name in ("recorder", "plant", "agent"):
            group.start(name, "idle", [], cwd=tmp_path)
        raise RuntimeError("the episode failed")
    assert stopped == ["agent", "recorder", "plant"]


def test_sigterm_interrupts_except_while_a_group_stops(tmp_path, monkeypatch):
    with pytest.raises(KeyboardInterrupt):
        sigterm_as_interrupt(15, None)
    group = ProcessGroup(tmp_path / "logs")
    (tmp_path / "idle.py").write_text("import time\ntime.sleep(60)\n")
    group.start("recorder", "idle", [], cwd=tmp_path)
    real_stop, seen = ProcessGroup.stop, []

    def stop_with_a_sigterm(self, name):
        sigterm_as_interrupt(15, None)  # a supervisor's SIGTERM arrives while the children stop
        seen.append(name)
        return real_stop(self, name)

    monkeypatch.setattr(ProcessGroup, "stop", stop_with_a_sigterm)
    assert group.stop_all() == {"recorder": -15} and seen == ["recorder"]


@pytest.mark.parametrize("by_sigterm, status, word", [(False, 130, "interrupted"), (True, 143, "terminated")])
def test_the_command_line_exits_128_plus_the_signal_that_stopped_it(monkeypatch, capsys, by_sigterm, status, word):
    import signal

    from services.cli import up
    from services.cli.main import main
    from services.cli.processes import sigterm_interrupts

    def stopped(_args):
        if not by_sigterm:
            raise KeyboardInterrupt  # Ctrl-C
        with sigterm_interrupts():
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(up, "cmd_up", stopped)
    assert main(["up"]) == status
    assert capsys.readouterr().err.strip() == f"etdeepc: {word}"
