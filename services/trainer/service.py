"""The trainer: RL training jobs on request, progress and finished policies on the bus.

``trainer/train`` takes (algorithm, rho, seed, steps, remote_solver) and answers at once with the
job id; the job runs in a worker thread (:func:`shared.rl.training.run_training`), optionally
solving DeePC through the solver service, publishes ``trainer/progress`` as it goes and, when it
ends, announces the policy file on ``trainer/policy`` with its SHA-256, so running agents can
switch to it. More jobs than ``max_jobs`` at once are refused with a ``busy`` error reply. A
remote-solver job whose solves keep failing (``max_solve_failures`` in a row: the solver is gone)
fails instead of training on held commands, and announces nothing.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from pydantic import Field, ValidationError
from pydantic_settings import SettingsConfigDict

from services.shell import ServiceSettings, answer_requests, declare_ready
from shared.arm.params import ArmParams
from shared.bus import Client, Publisher, Request, open_bus
from shared.errors import EtdeepcError, SolverError
from shared.messages import PolicyAnnouncement, SolveReply, SolveRequest, TrainAccepted, TrainProgress, TrainRequest
from shared.policy_swap import sha256_of
from shared.topics import POLICY, PROGRESS, SOLVE, TRAIN

log = logging.getLogger(__name__)
_REQUEST_FIELD = {"algo": "algorithm"}  # TrainConfig's names of TrainRequest's fields, where they differ


class TrainerSettings(ServiceSettings):
    """Settings of the trainer service (env prefix ETDEEPC_TRAINER_)."""

    model_config = SettingsConfigDict(env_prefix="ETDEEPC_TRAINER_", cli_prog_name="python -m services.trainer")

    out_dir: Path = Field(Path("runs/training"), description="each job writes into <out_dir>/<job id>/")
    max_jobs: int = Field(1, ge=1, description="jobs running at once; more are refused as busy (jobs share "
                                               "the process's random generators: beyond 1, a seed no longer "
                                               "gives the same run)")
    solve_deadline_s: float = Field(1.0, gt=0, description="deadline of a remote solve during training, s")
    horizon: int = Field(25, ge=2, description="prediction horizon N of the solver's data model")
    max_solve_failures: int = Field(
        200, ge=1, description="remote solves failing in a row (200: a whole episode) after which a job fails")


class JobCancelledError(EtdeepcError):
    """The trainer is stopping: the job ends at its next progress report."""


class SolverLostError(EtdeepcError):
    """A remote-solver job's solves kept failing: whatever it learned, it learned without DeePC."""


class Trainer:
    """Accepts jobs and runs them in worker threads."""

    def __init__(self, settings: TrainerSettings, progress: Publisher[TrainProgress],
                 policies: Publisher[PolicyAnnouncement], solver: Client[SolveRequest, SolveReply]) -> None:
        self.settings, self.progress, self.policies, self.solver = settings, progress, policies, solver
        self.running: set[str] = set()
        self.threads: list[threading.Thread] = []
        self.cancel = threading.Event()
        self.lock = threading.Lock()
        self.jobs = 0

    def handle(self, request: Request[TrainRequest, TrainAccepted]) -> None:
        """Validate the job, answer with its id, start it."""
        from shared.rl.training import TrainConfig

        job = request.message
        try:
            config = TrainConfig(algo=job.algorithm, rho=job.rho, seed=job.seed, steps=job.steps)
        except ValidationError as exc:
            first = exc.errors()[0]
            field = ".".join(str(p) for p in first["loc"])
            request.fail("input", first["msg"], _REQUEST_FIELD.get(field, field))
            return
        with self.lock:
            if len(self.running) >= self.settings.max_jobs:
                request.fail("busy", f"{len(self.running)} job(s) running: {', '.join(sorted(self.running))}")
                return
            self.jobs += 1
            job_id = (f"{config.algo}-rho{config.rho:g}-seed{config.seed}-{time.strftime('%Y%m%dT%H%M%S')}"
                      f"-{self.jobs}")
            self.running.add(job_id)
        out_dir = self.settings.out_dir / job_id
        request.reply(TrainAccepted(job_id=job_id, out_dir=str(out_dir)))
        thread = threading.Thread(target=self.train, args=(job_id, job, config, out_dir), name=job_id)
        self.threads.append(thread)
        thread.start()

    def train(self, job_id: str, job: TrainRequest, config, out_dir: Path) -> None:
        """Run one job to the end; its outcome goes on the bus either way."""
        from shared.remote_solve import RemoteSolve
        from shared.rl.training import run_training

        reached = 0  # steps done at the last progress report

        def on_progress(done: int, total: int) -> None:
            nonlocal reached
            reached = done
            if self.cancel.is_set():
                raise JobCancelledError(f"job {job_id} cancelled at step {done}: the trainer is stopping")
            self.progress.put(TrainProgress(job_id=job_id, step=done, total_steps=total))

        def call_solver(request: SolveRequest) -> SolveReply:
            if self.cancel.is_set():  # with the solver gone too, every step would wait out the deadline
                raise JobCancelledError(f"job {job_id} cancelled: the trainer is stopping")
            return self.solver.call(request)

        max_abs_steps = ArmParams().actuator.max_abs_steps
        remote = RemoteSolve(call_solver, self.settings.horizon, max_abs_steps, self.settings.solve_deadline_s)
        failed = 0  # remote solves in a row without a plan

        def solve_remotely(u_ini, y_ini, ref):  # the loop's SolveFn
            # A failed solve forces the next step's, so a dead solver fails every step: the plant then
            # holds its last command for the rest of the job and the policy learns nothing of DeePC.
            nonlocal failed
            try:
                plan = remote(u_ini, y_ini, ref)
            except (SolverError, TimeoutError) as exc:
                failed += 1
                if failed >= self.settings.max_solve_failures:
                    raise SolverLostError(f"job {job_id}: {failed} remote solves in a row failed (last: {exc}); "
                                          "no policy is announced") from None
                raise
            failed = 0
            return plan

        solve = solve_remotely if job.remote_solver else None
        log.info("job %s: %s rho %g seed %d, %d steps%s", job_id, config.algo, config.rho, config.seed,
                 config.steps, " (remote solver)" if solve else "")
        try:
            path = run_training(config, out_dir, on_progress=on_progress, solve=solve)
            self.policies.put(PolicyAnnouncement(job_id=job_id, path=str(path.resolve()), sha256=sha256_of(path),
                                                 algorithm=config.algo, rho=config.rho, seed=config.seed,
                                                 steps=config.steps))
            self.progress.put(TrainProgress(job_id=job_id, step=config.steps, total_steps=config.steps, done=True))
            log.info("job %s: policy %s announced", job_id, path)
        except JobCancelledError as exc:
            log.info("%s", exc)
            self.progress.put(TrainProgress(job_id=job_id, step=reached, total_steps=config.steps, done=True,
                                            error=f"cancelled: {exc}"))
        except Exception as exc:  # a failed job is reported, the trainer keeps serving
            log.exception("job %s failed", job_id)
            self.progress.put(TrainProgress(job_id=job_id, step=reached, total_steps=config.steps, done=True,
                                            error=f"{type(exc).__name__}: {exc}"))
        finally:
            with self.lock:
                self.running.discard(job_id)


def run(settings: TrainerSettings, stop: threading.Event) -> int:
    """Serve training requests until ``stop``; running jobs are cancelled and reported as such."""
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
