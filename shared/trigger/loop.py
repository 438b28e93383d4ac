"""The event-triggered SVD-DeePC loop of the paper's Algorithm 1, one sample at a time.

Transport-free: the solver is any callable ``solve(u_ini, y_ini, ref) -> Plan`` that raises
:class:`SolverError` (or ``TimeoutError``) on failure, so the same loop runs in-process, in the RL
environment and in the distributed agent (where ``solve`` queries a remote solver).

Timing convention (as the reference): at step t the policy sees s_t built from the previous
sample, e_{t-1} = r_{t-1} - y_{t-1} (at t = 0: r_0 - y_0 of the start pose, de = 0); the command
u_t is applied and the plant answers with y_t, which :meth:`observe` records.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from shared.deepc.config import DeePCConfig
from shared.deepc.plan import Plan
from shared.errors import SolverError
from shared.references import preview
from shared.trigger.supervisor import Decision, PlanBuffer, Reason, Supervisor

SolveFn = Callable[[np.ndarray, np.ndarray, np.ndarray], Plan]


@dataclass(frozen=True, slots=True)
class StepOutcome:
    """What the loop did at one step.

    Attributes:
        command: (m,) integer step command applied at this step.
        decision: proposed a_t, effective delta_t and the reason.
        solve_time_s: wall time of the solve call (0 when none).
        solve_error: message of a failed or timed-out solve, else None.
        buffer_left: inputs left in the plan buffer after this step.
        plan: the fresh plan when one was computed.
    """

    command: np.ndarray
    decision: Decision
    solve_time_s: float
    solve_error: str | None
    buffer_left: int
    plan: Plan | None


class EventTriggeredLoop:
    """Plan buffer + supervisor + past-data windows around a solver.

    Args:
        solve: the DeePC solver call.
        config: horizons of the controller (T_ini, N).
        max_reuse: reuses of a plan before a solve is forced; default N - 1 (the whole plan).
        clock: timer for the decision time (``time.perf_counter``).
    """

    def __init__(self, solve: SolveFn, config: DeePCConfig, max_reuse: int | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.solve = solve
        self.config = config
        self.buffer = PlanBuffer()
        self.supervisor = Supervisor(config.horizon - 1 if max_reuse is None else max_reuse)
        self.clock = clock
        self.reset(np.zeros(3), np.zeros(3))  # a placeholder episode; every user resets first

    def reset(self, y0_mm: np.ndarray, r0_mm: np.ndarray) -> np.ndarray:
        """Start an episode at rest: u_ini = 0 (motor steps), y_ini = y0 (3,) mm repeated; returns s_0 (6,) mm.

        ``r0_mm`` (3,) is the first reference sample, so that e_0 = r_0 - y_0.
        """
        t_ini = self.config.t_ini
        self.u_ini = np.zeros((t_ini, 3))
        self.y_ini = np.tile(np.asarray(y0_mm, dtype=float), (t_ini, 1))
        self.last_command = np.zeros(3)
        self.buffer.clear()
        self.supervisor.last_failed = False
        self.error = np.asarray(r0_mm, dtype=float) - np.asarray(y0_mm, dtype=float)
        self.delta_error = np.zeros(3)
        return self.observation

    @property
    def observation(self) -> np.ndarray:
        """s_t = [e, de] (6,), mm."""
        return np.concatenate((self.error, self.delta_error))

    def step(self, reference: np.ndarray, t: int, proposed: bool) -> StepOutcome:
        """Decide delta_t (eq. 8), solve if so, and pick the command u_t for step ``t`` (Algorithm 1).

        Args:
            reference: (T, 3) reference, mm; the solve previews rows t .. t + N - 1.
            t: index of this step.
            proposed: the policy's a_t.

        Returns:
            what was done; its ``command`` (3,) is u_t in whole steps.
        """
        decision = self.supervisor.decide(proposed, self.buffer)
        solve_time, error, plan = 0.0, None, None
        command = None
        if decision.solve:
            window = preview(reference, t, self.config.horizon)
            start = self.clock()
            try:
                plan = self.solve(self.u_ini, self.y_ini, window)
            except (SolverError, TimeoutError) as exc:
                error = str(exc) or type(exc).__name__
            solve_time = self.clock() - start
            self.supervisor.last_failed = plan is None
            if plan is not None:
                command = self.buffer.load(plan.u_steps)
        if command is None:
            # Skipped, or the solve failed: use the buffer; with nothing left, hold the last command.
            buffered = self.buffer.pop()
            command = self.last_command.copy() if buffered is None else buffered
        self.last_command = command
        return StepOutcome(command, decision, solve_time, error, len(self.buffer), plan)

    def observe(self, y_mm: np.ndarray, r_mm: np.ndarray) -> np.ndarray:
        """Record y_t (3,) mm after u_t, with r_t (3,) mm: shift the past windows and return s_{t+1} (6,) mm."""
        self.u_ini = np.vstack((self.u_ini[1:], self.last_command))
        self.y_ini = np.vstack((self.y_ini[1:], y_mm))
        error = np.asarray(r_mm, dtype=float) - y_mm
        self.delta_error = error - self.error
        self.error = error
        return self.observation


__all__ = ["EventTriggeredLoop", "Reason", "SolveFn", "StepOutcome"]
