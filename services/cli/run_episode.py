"""`etdeepc run`: one episode on the running agent of a deployment (``agent/run``).

The request carries only the options given; the agent fills in the rest from its own settings
(its policy in use, reference, steps, seed and rho). Policy and reference files are paths as the
agent sees them (in a container: under ``/data/runs``), so the agent checks them, not this command.

Exit status: 0 with the summary; 2 when the agent refuses the request (the field it blames named)
or the episode fails, or there is no router; 3 when nothing answers in time (no agent alive within
--wait-s, no summary within --timeout-s). A query lost on the way (a router restarted during the
episode) is not the end: the summary the agent publishes on ``agent/episode`` is awaited instead,
until no agent has been alive for --wait-s.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable

from services.cli.evaluate import REPORTED
from services.cli.options import emit_json, key_values, positive_float, positive_int, seed_arg
from services.cli.remote import (
    add_bus_options,
    call,
    open_session,
    refusal,
    service_list,
    timed_out,
    wait_for_service,
)
from shared.bus import Bus, Subscription
from shared.codec import RemoteError
from shared.errors import EtdeepcError
from shared.messages import EpisodeRequest, EpisodeSummary
from shared.topics import EPISODE, RUN

log = logging.getLogger(__name__)
_FIELDS = ("policy", "reference", "steps", "seed", "rho")  # the options that become EpisodeRequest's fields
_SHOWN = (*REPORTED, "solves", "solve_failures", "wall_time_s")


def episode_request(args: argparse.Namespace) -> EpisodeRequest:
    """The request of the options given (a value out of range: a ValidationError naming its field)."""
    return EpisodeRequest(**{name: value for name in _FIELDS if (value := getattr(args, name)) is not None})


def describe(summary: EpisodeSummary) -> str:
    """The summary as one line: what ran, then ``key=value`` of the metrics."""
    values = summary.model_dump(by_alias=True)
    return (f"episode {summary.episode}: {summary.policy} on {summary.reference} ({summary.clock}, seed "
            f"{summary.seed}, rho {summary.rho:g}): {key_values(values, _SHOWN)}")


def may_answer(request: EpisodeRequest, sent_at: float, slack_s: float = 1.0) -> Callable[[EpisodeSummary], bool]:
    """Whether a summary on ``agent/episode`` can be that of ``request``, sent at ``sent_at``
    (monotonic s): the fields the request set are the summary's, and the episode started after it
    (within ``slack_s``). Another client's episode or a replayed summary fails one or the other."""
    # what the request asked for (a policy file's summary names the policy otherwise)
    wanted = request.model_dump(include={"reference", "steps", "seed", "rho"}, exclude_none=True)

    def accept(summary: EpisodeSummary) -> bool:
        ran = summary.model_dump(include=set(wanted))
        return ran == wanted and summary.wall_time_s <= time.monotonic() - sent_at + slack_s

    return accept


def summary_after_a_lost_query(bus: Bus, summaries: Subscription[EpisodeSummary], request: EpisodeRequest,
                               sent_at: float, left_s: float, absent_s: float) -> EpisodeSummary | None:
    """The next summary on ``agent/episode`` that can be ``request``'s (sent at ``sent_at``,
    monotonic s; :func:`may_answer`) within ``left_s`` s; None sooner once no agent has been alive
    for ``absent_s`` s (a restarted router is back, with the agent's token, in seconds)."""
    accept = may_answer(request, sent_at)
    deadline, absent_since = time.monotonic() + left_s, None
    while (left := deadline - time.monotonic()) > 0:
        if (summary := summaries.recv_where(accept, min(left, 1.0))) is not None:
            return summary
        if "agent" in bus.alive():
            absent_since = None
        elif absent_since is None:
            absent_since = time.monotonic()
        elif time.monotonic() - absent_since >= absent_s:
            return None
    return None


def cmd_run(args: argparse.Namespace) -> int:
    """Run one episode on the running agent and print its metrics."""
    request = episode_request(args)  # bad input is named before any session is opened
    with open_session(args, args.wait_s) as bus:
        client = bus.client(RUN, args.timeout_s)
        summaries = bus.fifo(EPISODE)  # the agent publishes every summary there too
        try:
            wait_for_service(bus, client, "agent", args.wait_s, args.require)
        except TimeoutError as exc:
            return timed_out(args.command, exc)
        while summaries.recv(0) is not None:  # earlier episodes' (the agent runs one at a time)
            pass
        started = time.monotonic()
        try:
            summary = call(client, request)
        except TimeoutError as exc:
            waited_s = time.monotonic() - started
            if waited_s >= args.timeout_s:  # the agent may still be running it
                return timed_out(args.command, TimeoutError(f"{exc} (an episode longer than --timeout-s goes on; "
                                                            "its summary goes out on agent/episode)"))
            # The query ended before its deadline. A router that restarted loses the query, not the
            # episode: the agent's summary of it may still come.
            log.warning("%s after %.1f s; waiting for the episode's summary on agent/episode", exc, waited_s)
            summary = summary_after_a_lost_query(bus, summaries, request, started, args.timeout_s - waited_s,
                                                 args.wait_s)
            if summary is None:
                return timed_out(args.command, TimeoutError(
                    f"{exc} after {waited_s:.1f} s, before --timeout-s: the agent or the router went away (no "
                    f"summary followed, and no agent was alive for --wait-s {args.wait_s:g} s)"))
        except KeyboardInterrupt:
            log.warning("the episode goes on in the agent; its summary goes out on agent/episode")
            raise
        except RemoteError as exc:
            raise EtdeepcError(f"{args.command}: {refusal('agent', exc)}") from None
    if args.json:
        emit_json(summary.model_dump(mode="json", by_alias=True))
    else:
        print(describe(summary))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `run`."""
    p = sub.add_parser("run", help="run one episode on the running agent of a deployment (agent/run)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    group = p.add_argument_group("episode (each defaults to the agent's setting)")
    group.add_argument("--policy", default=None,
                       help="periodic | threshold:<mm> | <policy file .zip> as the agent sees it; the agent keeps "
                            "using it afterwards (default: the policy in use)")
    group.add_argument("--reference", default=None, help="circle | multistep | file:<path.csv> as the agent sees it")
    group.add_argument("--steps", type=positive_int, default=None, help="episode length, samples")
    group.add_argument("--seed", type=seed_arg, default=None, help="measurement-noise seed of the plant")
    group.add_argument("--rho", type=float, default=None, help="trigger penalty of the reported return (>= 0)")
    add_bus_options(p)
    p.add_argument("--wait-s", type=positive_float, default=10.0,
                   help="how long to wait for the router and the agent's liveliness token, s (default 10); "
                        "after a lost query, how long the agent may be absent")
    p.add_argument("--require", type=service_list, default=["plant", "mocap", "solver"],
                   help="services that must be alive too, comma-separated (default plant,mocap,solver; '' for "
                        "none): an agent without a solver would run the whole episode on held commands")
    p.add_argument("--timeout-s", type=positive_float, default=600.0,
                   help="how long the episode may take, s (default 600; a wall-clock episode takes steps / rate)")
    p.add_argument("--json", action="store_true", help="print the episode summary as one JSON object")
    p.set_defaults(func=cmd_run)
