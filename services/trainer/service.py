"""The trainer: RL training jobs on request, progress and finished policies on the bus.

``trainer/train`` takes (algorithm, rho, seed, steps, remote_solver) and answers at once with the
job id; the job runs :func:`shared.rl.training.run_training` in a spawned process of its own
(:mod:`services.trainer.job`), so its seed gives the same run whatever else runs. The trainer
keeps the bus: a thread per job publishes the process's ``trainer/progress``, makes its remote
solves through the solver service when it asks, and, when it ends, announces the policy file on
``trainer/policy`` with its SHA-256, so running agents can switch to it. More jobs than
``max_jobs`` at once are refused with a ``busy`` error reply. A remote-solver job whose solves
keep failing (``max_solve_failures`` in a row: the solver is gone) fails instead of training on
held commands, and announces nothing; so does a job whose process dies (its exit code is the error).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import signal
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.shell import ServiceSettings, answer_requests, declare_ready, make_dir
from services.trainer.job import JobCancelledError, JobSpec, run_job
from shared.bus import Client, Publisher, Request, open_bus
from shared.errors import EtdeepcError, InputError
from shared.limits import WaitSeconds
from shared.messages import (
    PolicyAnnouncement,
    SolveReply,
    SolveRequest,
    TrainAccepted,
    TrainProgress,
    TrainRequest,
)
from shared.policy_swap import sha256_of
from shared.topics import POLICY, PROGRESS, SOLVE, TRAIN

if TYPE_CHECKING:
    from shared.rl.training import TrainConfig

log = logging.getLogger(__name__)
_REQUEST_FIELD = {"algo": "algorithm"}  # TrainConfig's names of TrainRequest's fields, where they differ
_SPAWN = multiprocessing.get_context("spawn")  # a fresh interpreter: nothing of the trainer's threads or generators
_EXIT_GRACE_S = 30.0  # how long a job's process may take to exit after its last message, s


class TrainerSettings(ServiceSettings):
    """Settings of the trainer service (env prefix ETDEEPC_TRAINER_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_TRAINER_", cli_prog_name="python -m services.trainer")

    out_dir: Path = Field(Path("runs/training"), description="each job writes into <out_dir>/<job id>/")
    max_jobs: int = Field(1, ge=1, description="jobs running at once, each in a process of its own (a seed "
                                               "gives the same run however many run; a process adds about 4 s "
                                               "of start-up to its job); more are refused as busy")
    solve_deadline_s: WaitSeconds = Field(1.0, description="deadline of a remote solve during training, s")
    max_solve_failures: int = Field(
        200, ge=1, description="remote solves failing in a row (200: a whole episode) after which a job fails")


class JobProcessError(EtdeepcError):
    """A job's process ended without telling its outcome (killed, crashed)."""


class Trainer:
    """Accepts jobs and runs each in a process of its own, watched from a thread of the trainer's."""

    def __init__(self, settings: TrainerSettings, progress: Publisher[TrainProgress],
                 policies: Publisher[PolicyAnnouncement], solver: Client[SolveRequest, SolveReply]) -> None:
        self.settings, self.progress, self.policies, self.solver = settings, progress, policies, solver
        self.running: set[str] = set()
        self.threads: list[threading.Thread] = []
        self.cancel = _SPAWN.Event()  # seen by every job's process
        self.lock = threading.Lock()
        self.jobs = 0

    def handle(self, request: Request[TrainRequest, TrainAccepted]) -> None:
        """Validate the job, answer with its id, start it."""
        from shared.rl.config import validated
        from shared.rl.training import TrainConfig

        job = request.message
        try:
            config = validated(TrainConfig, {"algo": job.algorithm, "rho": job.rho, "seed": job.seed,
                                             "steps": job.steps})
        except InputError as exc:  # reported, logged and answered as every rejected request is
            raise InputError(_REQUEST_FIELD.get(exc.field, exc.field), exc.message) from None
        with self.lock:
            if len(self.running) >= self.settings.max_jobs:
                request.fail("busy", f"{len(self.running)} job(s) running: {', '.join(sorted(self.running))}")
                return
            self.jobs += 1
            utc = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())  # as recordings and `up` runs are named
            job_id = f"{config.algo}-rho{config.rho:g}-seed{config.seed}-{utc}-{self.jobs}"
            self.running.add(job_id)
        out_dir = self.settings.out_dir / job_id
        request.reply(TrainAccepted(job_id=job_id, out_dir=str(out_dir)))
        thread = threading.Thread(target=self.train, args=(job_id, job, config, out_dir), name=job_id)
        self.threads.append(thread)
        thread.start()

    def train(self, job_id: str, job: TrainRequest, config: TrainConfig, out_dir: Path) -> None:
        """Run one job in its own process to the end; its outcome goes on the bus either way."""
        from shared.controller import default_controller

        reached = 0  # steps done at the last progress report

        def on_progress(done: int, total: int) -> None:
            nonlocal reached
            reached = done
            self.progress.put(TrainProgress(job_id=job_id, step=done, total_steps=total))

        log.info("job %s: %s rho %g seed %d, %d steps%s", job_id, config.algo, config.rho, config.seed,
                 config.steps, " (remote solver)" if job.remote_solver else "")
        try:
            spec = JobSpec(job_id, config, out_dir, job.remote_solver,
                           self.settings.solve_deadline_s, self.settings.max_solve_failures,
                           default_controller(config.data_seed))
            outcome = self._run_process(spec, on_progress)
            if outcome[0] == "done":
                self._announce(spec, Path(outcome[1]))
                return
        except Exception as exc:  # the trainer's side failed (the bus, the policy file); the process is ended
            outcome = ("error", type(exc).__name__, str(exc), traceback.format_exc())
        finally:
            with self.lock:
                self.running.discard(job_id)
        _, kind, message, trace = outcome
        self._report_failure(job_id, config, kind, message, trace, steps_run(out_dir, reached))

    def _run_process(self, spec: JobSpec, on_progress: Callable[[int, int], None]) -> tuple:
        """Start the job's process and serve it (progress, solves) until its last message, which is returned:
        ``("done", path)`` or ``("error", type name, message, traceback)`` (see :mod:`services.trainer.job`)."""
        ours, theirs = _SPAWN.Pipe()
        process = _SPAWN.Process(target=run_job, name=spec.job_id, daemon=True,
                                 args=(spec, theirs, self.cancel, logging.getLogger().getEffectiveLevel()))
        try:
            process.start()
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()  # the child holds the only other end now: its death is an EOF here
        try:
            while True:
                try:
                    message = ours.recv()
                except (EOFError, OSError):  # OSError: it died in the middle of a message
                    process.join(_EXIT_GRACE_S)
                    return ("error", JobProcessError.__name__, _describe_exit(process.exitcode), None)
                if message[0] == "progress":
                    on_progress(message[1], message[2])
                elif message[0] == "solve":
                    answer = self._solve(message[1])
                    with contextlib.suppress(OSError):  # it died while we solved: the next recv says how
                        ours.send(answer)
                else:
                    return message
        except BaseException:
            process.kill()
            raise
        finally:
            ours.close()
            process.join(_EXIT_GRACE_S)  # it has sent its outcome and is on its way out
            if process.exitcode is None:
                log.warning("job %s: its process did not exit after its outcome: killing it", spec.job_id)
                process.kill()
                process.join()

    def _solve(self, request: SolveRequest) -> tuple[str, SolveReply | str]:
        """One remote solve for a job's process: the reply, or the failure as the job's loop takes it."""
        try:
            return "reply", self.solver.call(request)
        except TimeoutError as exc:
            return "timeout", str(exc)
        except EtdeepcError as exc:  # an error reply or a malformed one: a SolverError to the loop
            return "solver_error", str(exc)

    def _announce(self, spec: JobSpec, path: Path) -> None:
        """Offer a finished job's policy file to the agents and report the job done."""
        config = spec.config
        self.policies.put(PolicyAnnouncement(job_id=spec.job_id, path=str(path.resolve()), sha256=sha256_of(path),
                                             algorithm=config.algo, rho=config.rho, seed=config.seed,
                                             steps=config.steps))
        self.progress.put(TrainProgress(job_id=spec.job_id, step=config.steps, total_steps=config.steps, done=True))
        log.info("job %s: policy %s announced", spec.job_id, path)

    def _report_failure(self, job_id: str, config: TrainConfig, kind: str, message: str, trace: str | None,
                        reached: int) -> None:
        """Publish how a job ended without a policy: ``kind`` is the error's type name, ``reached`` the
        steps done at its last progress report."""
        if kind == JobCancelledError.__name__:
            log.info("%s", message)
            error = f"cancelled: {message}"
        else:  # with the child's traceback, if any: the cause stays in the trainer's log
            log.error("job %s failed: %s: %s%s", job_id, kind, message, f"\n{trace.rstrip()}" if trace else "")
            error = f"{kind}: {message}"
        self.progress.put(TrainProgress(job_id=job_id, step=reached, total_steps=config.steps, done=True,
                                        error=error))


def steps_run(out_dir: Path, reported: int) -> int:
    """The steps a stopped job ran: as its ``interrupted.json`` records them, else ``reported`` (those
    done at its last progress report, which comes every 100 steps)."""
    from shared.rl.training import interrupted_steps

    recorded = interrupted_steps(out_dir)
    return reported if recorded is None else max(reported, recorded)


def _describe_exit(code: int | None) -> str:
    """Why a job's process ended without an outcome, from its exit code (negative: the signal)."""
    if code is not None and code < 0:
        with contextlib.suppress(ValueError):
            return f"the job's process was killed by {signal.Signals(-code).name} (exit code {code})"
    return f"the job's process exited with code {code} before it finished"


def run(settings: TrainerSettings, stop: threading.Event) -> int:
    """Serve training requests until ``stop``; running jobs are cancelled and reported as such."""
    make_dir(settings.out_dir, "out_dir")  # a bad directory is named at start, not at the first job
    with open_bus(settings, "trainer") as bus:
        trainer = Trainer(settings, bus.publisher(PROGRESS, express=False), bus.publisher(POLICY, express=False),
                          bus.client(SOLVE, settings.solve_deadline_s))
        server = bus.serve(TRAIN)
        declare_ready(bus, settings)
        log.info("trainer ready on %s (jobs write to %s)", server.key, settings.out_dir)
        answer_requests(server, trainer.handle, stop)
        if trainer.running:
            log.warning("stopping: cancelling %s", ", ".join(sorted(trainer.running)))
        trainer.cancel.set()
        for thread in trainer.threads:
            thread.join()  # a job stops at its next progress report (every 100 steps)
    return 0
