"""The event-triggered loop's bookkeeping around a scripted solver: observation, windows, timing."""

import numpy as np
import pytest

from shared.deepc.config import DeePCConfig
from shared.deepc.plan import Plan
from shared.trigger.loop import EventTriggeredLoop

CONFIG = DeePCConfig(t_ini=3, horizon=4)


class _Scripted:
    """A solver that records its arguments and plans u_k = base + k (steps)."""

    def __init__(self, base=(10.0, 20.0, 30.0)):
        self.base = np.asarray(base)
        self.calls = []

    def __call__(self, u_ini, y_ini, ref):
        self.calls.append((u_ini.copy(), y_ini.copy(), ref.copy()))
        u = self.base + np.arange(CONFIG.horizon)[:, None]
        return Plan(u, np.zeros((CONFIG.horizon, 3)), 0, "scripted", 0)


class _Clock:
    """Advances by 0.5 s per reading, from 100 s."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        self.now += 0.5
        return self.now


def test_observation_is_the_error_r_minus_y_and_its_change():
    loop = EventTriggeredLoop(_Scripted(), CONFIG)
    y0, r0 = np.array([0.0, 0.0, -93.0]), np.array([1.0, -2.0, -90.0])
    assert loop.reset(y0, r0).tolist() == [1.0, -2.0, 3.0, 0.0, 0.0, 0.0]
    y1, r1 = np.array([0.5, 0.0, -91.0]), np.array([2.0, -2.0, -90.0])
    s1 = loop.observe(y1, r1)
    assert s1[:3] == pytest.approx([1.5, -2.0, 1.0])  # e_1 = r_1 - y_1
    assert s1[3:] == pytest.approx([0.5, 0.0, -2.0])  # de_1 = e_1 - e_0


def test_past_windows_shift_oldest_out_newest_in():
    solver = _Scripted()
    loop = EventTriggeredLoop(solver, CONFIG)
    reference = np.tile([0.0, 0.0, -90.0], (10, 1))
    loop.reset(np.array([0.0, 0.0, -93.0]), reference[0])
    for t in range(2):
        outcome = loop.step(reference, t, proposed=False)
        loop.observe(np.array([t + 1.0, 0.0, -93.0]), reference[t])
    assert outcome.command.tolist() == [11.0, 21.0, 31.0]  # the second buffered input
    assert loop.u_ini.tolist() == [[0, 0, 0], [10, 20, 30], [11, 21, 31]]
    assert loop.y_ini.tolist() == [[0, 0, -93], [1, 0, -93], [2, 0, -93]]


def test_the_solve_sees_the_reference_window_from_this_step():
    solver = _Scripted()
    loop = EventTriggeredLoop(solver, CONFIG)
    reference = np.column_stack((np.arange(10.0), np.zeros(10), np.full(10, -90.0)))
    loop.reset(np.array([0.0, 0.0, -93.0]), reference[0])
    for t in range(3):
        loop.step(reference, t, proposed=True)
        loop.observe(np.array([0.0, 0.0, -93.0]), reference[t])
    assert [call[2][:, 0].tolist() for call in solver.calls] == [[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5]]


def test_decision_time_is_the_wall_time_of_the_solve_call():
    loop = EventTriggeredLoop(_Scripted(), CONFIG, clock=_Clock())
    reference = np.tile([0.0, 0.0, -90.0], (10, 1))
    loop.reset(np.array([0.0, 0.0, -93.0]), reference[0])
    solved = loop.step(reference, 0, proposed=True)
    skipped = loop.step(reference, 1, proposed=False)
    assert solved.solve_time_s == pytest.approx(0.5) and skipped.solve_time_s == 0.0
