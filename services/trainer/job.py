"""One training job in a process of its own: the child's entry point and what it tells the trainer.

The trainer starts :func:`run_job` in a spawned process for every job, so that a job has the
process's random generators (SB3 seeds the global python, numpy and torch ones) and a core to
itself. The child never touches the bus; over its end of a pipe it sends, in this order:

* ``("progress", done, total)`` every 100 steps;
* ``("solve", SolveRequest)`` for each remote solve (``remote_solver`` jobs), and then waits
  for the trainer's answer: ``("reply", SolveReply)``, ``("timeout", message)`` or
  ``("solver_error", message)``, which become the reply, ``TimeoutError`` or :class:`SolverError`
  as the loop expects them;
* last, ``("done", policy path)`` or ``("error", type name, message, traceback)``.

``cancel`` set (the trainer is stopping) ends the job at its next progress report or solve with
:class:`JobCancelledError`, which comes back as an ``("error", "JobCancelledError", ...)``.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from shared.errors import EtdeepcError, SolverError

if TYPE_CHECKING:
    from multiprocessing.connection import Connection
    from multiprocessing.synchronize import Event

    import numpy as np

    from shared.controller import Controller
    from shared.deepc.plan import Plan
    from shared.messages import SolveReply, SolveRequest
    from shared.rl.training import TrainConfig
    from shared.trigger.loop import SolveFn


class JobCancelledError(EtdeepcError):
    """The trainer is stopping: the job ends at its next progress report."""


class SolverLostError(EtdeepcError):
    """A remote-solver job's solves kept failing: whatever it learned, it learned without DeePC."""


@dataclass(frozen=True)
class JobSpec:
    """What a job's process needs (picklable: it crosses to the spawned process).

    Attributes:
        job_id: the trainer's name of the job.
        config: the training run.
        out_dir: where the run writes its files.
        remote_solver: solve DeePC through the trainer (and so the solver service).
        solve_deadline_s: deadline of one remote solve, s (sent with each request).
        max_solve_failures: remote solves failing in a row after which the job fails.
        controller: the DeePC stack of ``config.data_seed``, built by the trainer once per data seed
            (it crosses pickled, and cold: see ``FastSolver.__getstate__``), so that a job's
            process does not spend seconds building it again.
    """

    job_id: str
    config: TrainConfig
    out_dir: Path
    remote_solver: bool
    solve_deadline_s: float
    max_solve_failures: int
    controller: Controller


def run_job(spec: JobSpec, conn: Connection, cancel: Event, log_level: int) -> None:
    """Entry point of a job's process: train, and send progress, solves and the outcome over ``conn``.

    Args:
        spec: the job.
        conn: the child's end of the pipe to the trainer (module docstring).
        cancel: the trainer's ``multiprocessing`` event, set when it stops.
        log_level: the trainer's logging level; the child logs to stderr.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the whole process group: the trainer cancels
    logging.basicConfig(level=log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s")
    try:
        outcome: tuple = ("done", str(_train(spec, conn, cancel)))
    except BaseException as exc:  # everything goes back to the trainer, which reports it
        outcome = ("error", type(exc).__name__, str(exc), traceback.format_exc())
    with contextlib.suppress(OSError):  # the trainer is gone: nobody is left to tell
        conn.send(outcome)
    conn.close()


def _train(spec: JobSpec, conn: Connection, cancel: Event) -> Path:
    from shared.rl.training import run_training

    def on_progress(done: int, total: int) -> None:
        if cancel.is_set():
            raise JobCancelledError(f"job {spec.job_id} cancelled at step {done}: the trainer is stopping")
        conn.send(("progress", done, total))

    solve = _remote_solve(spec, conn, cancel) if spec.remote_solver else None
    return run_training(spec.config, spec.out_dir, on_progress=on_progress, solve=solve, controller=spec.controller)


def _remote_solve(spec: JobSpec, conn: Connection, cancel: Event) -> SolveFn:
    """The loop's solve callable, each solve asked of the trainer; fails the job with
    :class:`SolverLostError` after ``max_solve_failures`` failed solves in a row."""
    from shared.arm.params import ArmParams
    from shared.remote_solve import RemoteSolve

    def ask_trainer(request: SolveRequest) -> SolveReply:
        if cancel.is_set():  # with the solver gone too, every step would wait out the deadline
            raise JobCancelledError(f"job {spec.job_id} cancelled: the trainer is stopping")
        conn.send(("solve", request))
        kind, answer = conn.recv()
        if kind == "reply":
            return answer
        raise TimeoutError(answer) if kind == "timeout" else SolverError(answer)

    horizon = spec.controller.model.config.horizon  # N of the solver's data model, the same defaults
    remote = RemoteSolve(ask_trainer, horizon, ArmParams().actuator.max_abs_steps, spec.solve_deadline_s)
    failed = 0  # remote solves in a row without a plan

    def solve_remotely(u_ini: np.ndarray, y_ini: np.ndarray, ref: np.ndarray) -> Plan:
        """The loop's SolveFn: (T_ini, 3) steps, (T_ini, 3) mm and (N, 3) mm -> the remote plan.

        A failed solve forces the next step's, so a dead solver fails every step: the plant then
        holds its last command for the rest of the job and the policy learns nothing of DeePC.
        """
        nonlocal failed
        try:
            plan = remote(u_ini, y_ini, ref)
        except (SolverError, TimeoutError) as exc:
            failed += 1
            if failed >= spec.max_solve_failures:
                raise SolverLostError(f"job {spec.job_id}: {failed} remote solves in a row failed (last: {exc}); "
                                      "no policy is announced") from None
            raise
        failed = 0
        return plan

    return solve_remotely
