"""Child processes are always stopped, even when stopping them is interrupted."""

import subprocess

import pytest

from services.cli.processes import ProcessGroup


def test_an_interrupted_stop_still_ends_the_child(tmp_path, monkeypatch):
    (tmp_path / "stubborn.py").write_text("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
                                          "print('ready', flush=True)\ntime.sleep(60)\n")
    group = ProcessGroup(tmp_path / "logs", grace_s=30)
    child = group.start("stubborn", "stubborn", [], cwd=tmp_path)
    while "ready" not in (tmp_path / "logs" / "stubborn.log").read_text():
        assert child.poll() is None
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
