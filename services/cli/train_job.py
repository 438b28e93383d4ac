"""`etdeepc train-job`: a training job on the running trainer of a deployment (``trainer/train``).

Named apart from `etdeepc train`, which trains in this process: a job runs in the trainer service,
writes into the trainer's output directory (in a container: ``/data/runs/training/<job id>``) and,
when it ends, is announced on ``trainer/policy``, so running agents can switch to its policy. The
command prints the job id and output directory, then follows ``trainer/progress`` with a progress
bar until the job ends and prints the announced policy file and its SHA-256 (``--no-wait``: only
the job). Then, when an agent is alive, it waits up to ``--verdict-s`` for the agent's verdict on
that file (``agent/policy``) and prints it: the agent uses the policy from its next step, or it
rejected the file, for the reason given, and keeps its policy.

Exit status: 0 with the announcement, whatever an agent made of it (the job succeeded; a rejection
is logged as a warning); 2 when the trainer refuses the job (``busy``, or the field it blames
named), the job ends with an error, or there is no router; 3 when nothing answers in time (no
trainer alive within --wait-s, no reply or progress report within --timeout-s).
"""

from __future__ import annotations

import argparse
import logging

from services.cli.options import emit_json, non_negative_float, positive_float, positive_int, seed_arg
from services.cli.remote import add_bus_options, call, open_session, refusal, timed_out, wait_for_service
from shared.bus import Bus, Subscription
from shared.codec import RemoteError
from shared.errors import EtdeepcError
from shared.messages import PolicyAnnouncement, PolicyStatus, TrainAccepted, TrainProgress, TrainRequest
from shared.progress import progress_bar
from shared.topics import POLICY, POLICY_STATUS, PROGRESS, TRAIN

log = logging.getLogger(__name__)


class JobFailedError(EtdeepcError):
    """The trainer reported that a job ended without a policy (its error, cancelled included)."""


def follow(progress: Subscription[TrainProgress], policies: Subscription[PolicyAnnouncement], job: TrainAccepted,
           total_steps: int, silence_s: float) -> PolicyAnnouncement:
    """Show the job's progress until it ends; returns its policy's announcement.

    Args:
        progress: ``trainer/progress``, subscribed before the job was asked for.
        policies: ``trainer/policy``, likewise (the trainer announces before its last progress report).
        job: the trainer's reply.
        total_steps: environment steps of the job (the bar's length until a report says otherwise).
        silence_s: longest wait for the job's next report or its announcement, s.

    Raises:
        JobFailedError: the job ended with an error.
        TimeoutError: nothing came from the job for ``silence_s`` s.
    """
    def mine(message: TrainProgress | PolicyAnnouncement) -> bool:
        return message.job_id == job.job_id

    with progress_bar(total_steps, job.job_id, "step") as bar:
        while True:
            report = progress.recv_where(mine, silence_s)
            if report is None:
                raise TimeoutError(f"no progress from job {job.job_id} for {silence_s:g} s (is the trainer still "
                                   "running? raise --timeout-s for a slow job)")
            bar.total = report.total_steps
            bar.update(report.step - bar.n)
            if report.done:
                break
    if report.error is not None:
        raise JobFailedError(f"job {job.job_id} ended at step {report.step} of {report.total_steps}: {report.error}")
    announcement = policies.recv_where(mine, silence_s)
    if announcement is None:
        raise TimeoutError(f"job {job.job_id} is done but its policy was not announced within {silence_s:g} s")
    return announcement


def agent_verdict(bus: Bus, statuses: Subscription[PolicyStatus], path: str, timeout_s: float) -> dict[str, object]:
    """What a running agent made of the policy file at ``path``: ``alive`` (an agent's token was
    present), and from its :class:`PolicyStatus` (None when no verdict came within ``timeout_s``)
    ``accepted``, ``active_policy`` and ``reason``. ``statuses`` is ``agent/policy``, subscribed
    before the job was asked for."""
    verdict: dict[str, object] = {"alive": "agent" in bus.alive(), "accepted": None, "active_policy": None,
                                  "reason": None}
    if verdict["alive"] and timeout_s > 0:
        status = statuses.recv_where(lambda s: s.path == path, timeout_s)
        if status is not None:
            verdict |= status.model_dump(include={"accepted", "active_policy", "reason"})
    return verdict


def verdict_line(verdict: dict[str, object], timeout_s: float) -> str:
    """The agent's verdict in words (see :func:`agent_verdict`)."""
    if not verdict["alive"]:
        return "agent: none running, so none switched to it"
    if verdict["accepted"] is None:
        return f"agent: no verdict within {timeout_s:g} s (--verdict-s)"
    if verdict["accepted"]:
        return f"agent: switched to {verdict['active_policy']} from its next step"
    return f"agent: rejected it ({verdict['reason']}); keeps {verdict['active_policy']}"


def cmd_train_job(args: argparse.Namespace) -> int:
    """Start a training job on the running trainer and follow it to its policy."""
    request = TrainRequest(algorithm=args.algorithm, rho=args.rho, seed=args.seed, steps=args.steps,
                           remote_solver=args.remote_solver)  # bad input is named before any session is opened
    with open_session(args, args.wait_s) as bus:
        # subscribed before the request, so that no report is missed
        progress, policies, statuses = bus.fifo(PROGRESS), bus.fifo(POLICY), bus.fifo(POLICY_STATUS)
        client = bus.client(TRAIN, args.timeout_s)
        try:
            wait_for_service(bus, client, "trainer", args.wait_s, ["solver"] if args.remote_solver else [])
            job = call(client, request)
        except TimeoutError as exc:
            return timed_out(args.command, exc)
        except RemoteError as exc:
            raise EtdeepcError(f"{args.command}: {refusal('trainer', exc)}") from None
        print(f"job {job.job_id}: writing to {job.out_dir}", flush=True)
        record: dict[str, object] = {"job_id": job.job_id, "out_dir": job.out_dir}
        if not args.no_wait:
            try:
                announcement = follow(progress, policies, job, request.steps, args.timeout_s)
            except TimeoutError as exc:
                return timed_out(args.command, exc)
            except JobFailedError as exc:
                raise EtdeepcError(f"{args.command}: {exc}") from None
            except KeyboardInterrupt:
                log.warning("job %s goes on in the trainer; its policy will be announced on trainer/policy",
                            job.job_id)
                raise
            record |= announcement.model_dump(mode="json", exclude={"version", "stamp_ns"})
            if not args.json:
                print(f"policy {record['path']} sha256 {record['sha256']}", flush=True)
            record["agent"] = agent_verdict(bus, statuses, announcement.path, args.verdict_s)
            if record["agent"]["accepted"] is False:
                log.warning("%s", verdict_line(record["agent"], args.verdict_s))
            elif not args.json:
                print(verdict_line(record["agent"], args.verdict_s))
    if args.json:
        emit_json(record)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `train-job`."""
    p = sub.add_parser("train-job", help="start a training job on the running trainer of a deployment "
                                         "(`train` trains in this process)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = TrainRequest.model_fields
    group = p.add_argument_group("job")
    group.add_argument("--algorithm", "--algo", default=defaults["algorithm"].default,
                       help=f"dqn | a2c | ppo (default {defaults['algorithm'].default})")
    group.add_argument("--rho", type=float, default=defaults["rho"].default,
                       help=f"price of one solve in the reward (default {defaults['rho'].default:g})")
    group.add_argument("--seed", type=seed_arg, default=defaults["seed"].default,
                       help=f"seed of the run (default {defaults['seed'].default})")
    group.add_argument("--steps", type=positive_int, default=defaults["steps"].default,
                       help=f"environment steps (default {defaults['steps'].default})")
    group.add_argument("--remote-solver", action="store_true",
                       help="solve DeePC through the deployment's solver service (default: in the job's process)")
    add_bus_options(p)
    p.add_argument("--wait-s", type=positive_float, default=10.0,
                   help="how long to wait for the router and the trainer's liveliness token (and with "
                        "--remote-solver the solver's), s (default 10)")
    p.add_argument("--timeout-s", type=positive_float, default=300.0,
                   help="longest wait for the trainer's reply and between the job's progress reports (every 100 "
                        "steps), s (default 300)")
    p.add_argument("--verdict-s", type=non_negative_float, default=10.0,
                   help="once the policy is announced, how long to wait for a running agent's verdict on it, s "
                        "(default 10; 0: do not wait)")
    p.add_argument("--no-wait", action="store_true", help="print the job and return; do not follow it")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object last: job_id and out_dir, and (unless --no-wait) the announcement's "
                        "path, sha256, algorithm, rho, seed and steps, and the agent's verdict (agent: alive, "
                        "accepted, active_policy, reason)")
    p.set_defaults(func=cmd_train_job)
