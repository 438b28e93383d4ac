"""Plan buffer and supervisory override (paper §III-D, eq. 8).

After a solve at t_last the controller applies u*_t and keeps u*_{t+1} .. u*_{t+N-1} in the
buffer. The supervisor forces a solve, whatever the policy proposes, when

* there is no plan (episode start),
* the plan has been used up (N - 1 reuses since the last solve), or
* the last solve failed or timed out.

Eq. (8) as printed forces the solve at t - t_last >= N - 1, one step before the buffer runs dry;
we follow the reference implementation, which uses every buffered input and forces the solve
after N - 1 reuses (``max_reuse`` sets a shorter limit).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from shared.errors import InputError


class Reason(enum.StrEnum):
    """Why a step solved (or did not)."""

    SKIP = "skip"  # policy said no, supervisor agreed: buffered input applied
    POLICY = "policy"  # policy asked for a solve
    EMPTY = "empty"  # no plan yet
    HORIZON = "horizon"  # plan used up (max_reuse reached)
    FAILED = "failed"  # the previous solve failed or timed out


@dataclass(frozen=True, slots=True)
class Decision:
    """Outcome of the override for one step: delta_t and the reason."""

    proposed: bool
    solve: bool
    reason: Reason


class PlanBuffer:
    """The inputs of the last plan that are still to be applied (rounded to whole steps)."""

    def __init__(self) -> None:
        self._inputs: list[np.ndarray] = []
        self.reuses = 0
        self.has_plan = False

    def clear(self) -> None:
        """Forget the plan (episode start)."""
        self._inputs.clear()
        self.reuses = 0
        self.has_plan = False

    def load(self, u_steps: np.ndarray) -> np.ndarray:
        """Store a fresh plan (N, m); returns its first input, to apply now."""
        rounded = np.rint(u_steps)
        self._inputs = list(rounded[1:])
        self.reuses = 0
        self.has_plan = True
        return rounded[0]

    def pop(self) -> np.ndarray | None:
        """Next buffered input, or None when the buffer is empty."""
        if not self._inputs:
            return None
        self.reuses += 1
        return self._inputs.pop(0)

    def __len__(self) -> int:
        return len(self._inputs)


class Supervisor:
    """The override of eq. (8)."""

    def __init__(self, max_reuse: int) -> None:
        if max_reuse < 0:
            raise InputError("max_reuse", f"must be >= 0, got {max_reuse}")
        self.max_reuse = max_reuse
        self.last_failed = False

    def decide(self, proposed: bool, buffer: PlanBuffer) -> Decision:
        """delta_t from the policy's a_t and the buffer state."""
        if not buffer.has_plan:
            return Decision(proposed, True, Reason.EMPTY)
        if self.last_failed:
            return Decision(proposed, True, Reason.FAILED)
        if len(buffer) == 0 or buffer.reuses >= self.max_reuse:
            return Decision(proposed, True, Reason.HORIZON)
        if proposed:
            return Decision(proposed, True, Reason.POLICY)
        return Decision(proposed, False, Reason.SKIP)
