"""Plan buffer and the supervisory override of eq. (8)."""

import numpy as np
import pytest

from shared.errors import InputError
from shared.trigger.supervisor import PlanBuffer, Reason, Supervisor


def _plan(n=25):
    return np.arange(n * 3, dtype=float).reshape(n, 3) + 0.4


def test_buffer_load_and_pop():
    buffer = PlanBuffer()
    assert not buffer.has_plan and buffer.pop() is None
    first = buffer.load(_plan())
    assert first.tolist() == [0.0, 1.0, 2.0] and len(buffer) == 24
    assert buffer.pop().tolist() == [3.0, 4.0, 5.0] and buffer.reuses == 1


def test_override_rules():
    buffer, supervisor = PlanBuffer(), Supervisor(max_reuse=24)
    assert supervisor.decide(False, buffer).reason is Reason.EMPTY
    buffer.load(_plan())
    assert supervisor.decide(False, buffer).reason is Reason.SKIP
    assert (len(buffer), buffer.reuses) == (24, 0)  # deciding takes nothing from the buffer
    assert not supervisor.decide(False, buffer).solve
    assert supervisor.decide(True, buffer).reason is Reason.POLICY
    for _ in range(24):
        assert not supervisor.decide(False, buffer).solve
        buffer.pop()
    decision = supervisor.decide(False, buffer)
    assert decision.solve and decision.reason is Reason.HORIZON and not decision.proposed
    supervisor.last_failed = True
    buffer.load(_plan())
    assert supervisor.decide(False, buffer).reason is Reason.FAILED


def test_shorter_reuse_limit():
    buffer, supervisor = PlanBuffer(), Supervisor(max_reuse=3)
    buffer.load(_plan())
    for _ in range(3):
        assert not supervisor.decide(False, buffer).solve
        buffer.pop()
    assert supervisor.decide(False, buffer).reason is Reason.HORIZON


def test_negative_reuse_limit_is_refused():
    with pytest.raises(InputError, match="max_reuse"):
        Supervisor(-1)


def test_a_reuse_limit_beyond_the_plan_still_never_runs_the_buffer_dry():
    buffer, supervisor = PlanBuffer(), Supervisor(max_reuse=100)
    buffer.load(np.zeros((25, 3)))
    for _ in range(24):
        assert not supervisor.decide(False, buffer).solve
        buffer.pop()
    assert supervisor.decide(False, buffer).reason is Reason.HORIZON
