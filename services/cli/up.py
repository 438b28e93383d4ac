"""`etdeepc up`: the whole distributed system on this machine, one episode, then everything stops.

An embedded Zenoh router (a Python session in router mode) listens on a free loopback port; the
plant, mocap, solver, agent, recorder and (when the RL stack is installed) trainer run as their
own processes connected to it. Once every liveliness token is present, the circle runs (lockstep
by default, so the result equals ``etdeepc evaluate`` for the same seed and policy), the recorder
finishes its MCAP file, the tracking plot is drawn from the recording, and the metrics are printed
with the keys of ``evaluate --json`` plus ``mcap`` (and written, with the provenance, to
``<run dir>/result.json``). Every child is stopped on success, error, Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import get_args

from services.cli.evaluate import REPORTED, warn_if_shorter_than_the_rmse_window
from services.cli.options import (
    PLOT_SUFFIXES,
    check_data_source,
    check_reward_rho,
    emit_json,
    key_values,
    output_dir,
    output_file,
    positive_float,
    positive_int,
    seed_arg,
)
from services.cli.processes import ProcessGroup
from services.cli.remote import call
from shared.bus import Bus
from shared.bus_query import DeadlineError
from shared.bus_router import open_local_router
from shared.dataset import Dataset
from shared.errors import EtdeepcError, InputError
from shared.files import write_text_atomically
from shared.messages import Backend, Clock, EpisodeRequest, EpisodeSummary
from shared.provenance import provenance
from shared.topics import RUN

log = logging.getLogger(__name__)

UP_LOCKSTEP_DEADLINE_S = 2.0  # the agent's solve deadline in a lockstep `up`, s: twice the agent's default, so that
# a loaded machine's slow solve does not break the match with `evaluate`
STOP_ORDER = ["agent", "trainer", "solver", "mocap", "plant", "hwtwin", "recorder"]  # the recorder last: it sees
# everything; the arm's stand-in after the plant, which homes the arm as it stops
ARMS = ("twin", "serial-twin")


def stand_in_limits(args: argparse.Namespace) -> tuple[float, float]:
    """The serial twin's stepper speed (steps/s) and acceleration (steps/s^2): as given, else the firmware's
    in revolutions, counted in the twin actuator's steps (its limits count 200 steps a revolution; the twin's 3200)."""
    from shared.arm.params import Actuator
    from shared.hw.arduino import ACCEL_STEPS_S2, FIRMWARE_STEPS_PER_REV, MAX_SPEED_STEPS_S

    per_step = Actuator().steps_per_rev / FIRMWARE_STEPS_PER_REV
    return (args.stepper_speed_steps_s or MAX_SPEED_STEPS_S * per_step,
            args.stepper_accel_steps_s2 or ACCEL_STEPS_S2 * per_step)


def service_args(args: argparse.Namespace, endpoint: str, run_dir: Path,
                 stand_in: dict | None = None) -> dict[str, list[str]]:
    """Command line of every service; ``stand_in``: the serial device and NatNet command port of the
    arm's stand-in, which the plant and the mocap then use as the real arm's."""
    bus = ["--connect", endpoint, "--mode", "client", "--log-level", "INFO"]
    data = ["--dataset", str(args.dataset)] if args.dataset else ["--data-seed", str(args.data_seed or 0)]
    clock = ["--clock", args.clock, "--rate-hz", str(args.rate_hz)]
    deadline_s = args.solve_deadline_s or (UP_LOCKSTEP_DEADLINE_S if args.clock == "lockstep" else None)
    deadline = ["--solve-deadline-s", str(deadline_s)] if deadline_s is not None else []  # else the agent's default
    children = {
        "recorder": [*bus, "--out", str(run_dir / "recording.mcap")],
        "plant": [*bus, *clock],
        "mocap": bus,
        "solver": [*bus, *data, "--backend", args.backend, "--replica", "solver-0"],
        "agent": [*bus, *clock, "--policy", args.policy, *deadline],
    }
    if stand_in is not None:
        speed, accel = stand_in_limits(args)
        children["plant"] += ["--arm", "serial", "--serial-port", stand_in["serial_port"],
                              "--stepper-speed-steps-s", str(speed), "--stepper-accel-steps-s2", str(accel)]
        children["mocap"] = [*bus, "--source", "natnet", "--natnet-transport", "unicast", "--natnet-server",
                             "127.0.0.1", "--natnet-interface", "127.0.0.1", "--natnet-command-port",
                             str(stand_in["natnet_command_port"])]
    if args.trainer and importlib.util.find_spec("shared.rl.training") is not None:
        children["trainer"] = [*bus, "--out-dir", str(run_dir / "training")]
    return children


def wait_ready(router: Bus, group: ProcessGroup, names: list[str], timeout_s: float) -> None:
    """Until every named service is alive; a child that exits meanwhile is reported at once (its log tail)."""
    deadline = time.monotonic() + timeout_s
    while True:
        group.check()
        try:
            router.wait_alive(names, min(1.0, max(0.05, deadline - time.monotonic())))
            return
        except TimeoutError:
            if time.monotonic() > deadline:
                raise


def _episode(router: Bus, group: ProcessGroup, request: EpisodeRequest, timeout_s: float) -> EpisodeSummary:
    """Ask the agent for the episode, watching the services meanwhile (a child that exits ends the wait)."""
    client = router.client(RUN, timeout_s)
    client.wait_for_server(timeout_s)
    try:
        return call(client, request, each_poll=group.check)
    except DeadlineError as exc:
        raise EtdeepcError(f"the episode did not end within --episode-timeout-s {timeout_s:g} s ({exc}); "
                           f"the services' logs are in {group.log_dir}") from None


def check_args(args: argparse.Namespace) -> None:
    """What can be checked before a service starts: the clock, the policy, the reference, rho and the outputs."""
    from shared.arm.params import ArmParams
    from shared.policy_spec import parse_policy
    from shared.reference_files import check_spec

    if args.arm != "serial-twin" and (args.stepper_speed_steps_s or args.stepper_accel_steps_s2):
        field = "stepper_speed_steps_s" if args.stepper_speed_steps_s else "stepper_accel_steps_s2"
        raise InputError(field, "the stepper limits are the serial twin's: give --arm serial-twin")
    if args.clock is None:
        args.clock = "wallclock" if args.arm == "serial-twin" else "lockstep"
    elif args.arm == "serial-twin" and args.clock != "wallclock":
        raise InputError("clock", "the serial twin runs on a wall clock, as the real arm does: give wallclock or "
                         "leave --clock out")
    parse_policy(args.policy)
    check_spec(args.reference, ArmParams(), args.steps)
    check_reward_rho(args.rho)
    check_data_source(args.dataset, args.data_seed)
    if args.dataset is not None:  # read once here: a bad file is named before any service starts
        Dataset.load(args.dataset)
    # the outputs last: checking them creates their directories, which bad input should not leave behind
    if args.plot is not None:
        output_file(args.plot, "plot", PLOT_SUFFIXES)
    if args.out_dir is not None and any(output_dir(args.out_dir, "out_dir").glob("*")):
        # its logs, services.json and recording would be overwritten before the recorder refused
        raise InputError("out_dir", f"{args.out_dir} is not empty (an earlier run?); name a new directory")


def new_run_dir(parent: Path, name: str) -> Path:
    """A directory ``parent/name`` made for this run alone: ``name-2``, ``name-3``, ... when another
    run (one started in the same second) has it."""
    parent.mkdir(parents=True, exist_ok=True)
    path, k = parent / name, 1
    while True:
        try:
            path.mkdir()
            return path
        except FileExistsError:
            k += 1
            path = parent / f"{name}-{k}"


def run_up(args: argparse.Namespace) -> dict:
    """Start, run one episode, stop; returns the result record."""
    check_args(args)
    start = time.perf_counter()
    run_dir = args.out_dir or new_run_dir(Path("runs"), f"up-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    request = EpisodeRequest(policy=args.policy, reference=args.reference, steps=args.steps, seed=args.seed,
                             rho=args.rho)
    router, endpoint = open_local_router()
    with router, ProcessGroup(run_dir / "logs", stop_order=STOP_ORDER) as group:
        stand_in = _start_stand_in(args, group, run_dir) if args.arm == "serial-twin" else None
        children = service_args(args, endpoint, run_dir, stand_in)
        for name, argv in children.items():
            group.start(name, f"services.{name}", argv)
        (run_dir / "services.json").write_text(json.dumps(
            {"endpoint": endpoint, "pids": {name: child.pid for name, child in group.children.items()}}, indent=2))
        try:
            wait_ready(router, group, list(children), args.start_timeout_s)
        except TimeoutError as exc:
            raise EtdeepcError(f"services did not start: {exc} (logs in {run_dir / 'logs'})") from None
        ready_s = time.perf_counter() - start
        log.info("all %d services alive after %.1f s; running the episode", len(children), ready_s)
        summary = _episode(router, group, request, args.episode_timeout_s)
        exit_codes = group.stop_all()
    bad = {name: code for name, code in exit_codes.items() if code != 0}
    if bad:
        log.warning("services ended with non-zero status: %s (logs in %s)", bad, run_dir / "logs")
    return _report(args, summary, run_dir, exit_codes, ready_s, time.perf_counter() - start)


def _start_stand_in(args: argparse.Namespace, group: ProcessGroup, run_dir: Path) -> dict:
    """Start the arm's stand-in (``services.hwtwin``); its serial device and NatNet command port once served."""
    ready = run_dir / "hwtwin.json"
    speed, accel = stand_in_limits(args)
    group.start("hwtwin", "services.hwtwin", ["--natnet-command-port", "0", "--ready-file", str(ready),
                                              "--stepper-speed-steps-s", str(speed),
                                              "--stepper-accel-steps-s2", str(accel), "--seed", str(args.seed)])
    deadline = time.monotonic() + args.start_timeout_s
    while not ready.exists():
        group.check()
        if time.monotonic() > deadline:
            raise EtdeepcError(f"the arm's stand-in did not start within {args.start_timeout_s:g} s "
                               f"(logs in {group.log_dir})")
        time.sleep(0.05)
    return json.loads(ready.read_text())


def _report(args: argparse.Namespace, summary: EpisodeSummary, run_dir: Path, exit_codes: dict[str, int],
            ready_s: float, wall_s: float) -> dict:
    from services.cli.plots import plot_episodes
    from shared.metrics import rmse_window
    from shared.recorded_episode import rebuild_episode
    from shared.recording import summarize
    from shared.recording_read import read_recording

    mcap = run_dir / "recording.mcap"
    recording = read_recording(mcap)
    log_from_recording, _ = rebuild_episode(recording, summary.episode)
    recorded = log_from_recording.metrics()
    values = summary.model_dump(by_alias=True)
    mismatch = {k: (values[k], recorded[k]) for k in ("rmse_mm", "trigger_rate", "steps") if values[k] != recorded[k]}
    if mismatch and summary.clock == "lockstep":  # each command has exactly one pose: the two must agree
        raise EtdeepcError(f"{mcap}: the recording disagrees with the agent's summary: {mismatch}")
    if mismatch:  # on a wall clock the agent reads the newest pose at its tick, not a pose per command
        log.info("recorded poses vs the poses the agent sampled on its clock: %s", mismatch)
    plot = args.plot or run_dir / "up.png"
    plot_episodes({summary.policy: log_from_recording}, plot,
                  f"{summary.policy} on {summary.reference} over the bus ({summary.clock}, seed {summary.seed})")
    warn_if_shorter_than_the_rmse_window(summary.steps)
    return {key: values[key] for key in REPORTED} | {
        "rmse_window_steps": rmse_window(summary.steps), "mcap": str(mcap), "plot": str(plot),
        "solves": summary.solves, "solve_failures": summary.solve_failures,
        "policy": summary.policy, "reference": summary.reference, "seed": summary.seed, "rho": summary.rho,
        "clock": summary.clock, "backend": args.backend, "recorded_messages": summarize(recording)["messages"],
        "services": sorted(exit_codes), "exit_codes": exit_codes, "ready_s": ready_s, "wall_time_s": wall_s,
        "run_dir": str(run_dir)}


def cmd_up(args: argparse.Namespace) -> int:
    """Run the distributed system once (see the module docstring)."""
    record = run_up(args)  # SIGTERM unwinds through the group, which stops all
    for key in REPORTED:
        log.info("%-16s %s", key, record[key])
    record = record | {"provenance": provenance(seed=args.seed)}
    write_text_atomically(Path(record["run_dir"]) / "result.json", json.dumps(record, indent=2) + "\n")
    if args.json:
        emit_json(record)
    else:
        print(key_values(record, (*REPORTED, "mcap", "plot")))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the subcommand."""
    p = sub.add_parser("up", help="run every service on loopback, one episode, record it, stop",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="periodic", help="periodic | threshold:<mm> | <policy file .zip>")
    p.add_argument("--reference", default="circle", help="circle | multistep | file:<path.csv> (default circle)")
    p.add_argument("--steps", type=positive_int, default=200, help="episode length (default 200)")
    p.add_argument("--seed", type=seed_arg, default=0, help="measurement-noise seed (default 0)")
    p.add_argument("--rho", type=float, default=0.5, help="trigger penalty of the reported return (default 0.5)")
    p.add_argument("--arm", choices=ARMS, default="twin",
                   help="twin: the digital twin plant and mocap (the default); serial-twin: the hardware path (the "
                   "plant's serial bridge, the mocap's NatNet reader) against the arm's stand-in (services.hwtwin)")
    p.add_argument("--stepper-speed-steps-s", type=positive_float, default=None,
                   help="serial-twin: the steppers' top speed, steps/s (default 1600: the firmware's 100 steps/s at "
                   "200 steps a revolution, in the twin's 3200)")
    p.add_argument("--stepper-accel-steps-s2", type=positive_float, default=None,
                   help="serial-twin: the steppers' acceleration, steps/s^2 (default 8000, likewise)")
    p.add_argument("--clock", choices=get_args(Clock), default=None,
                   help="lockstep (deterministic, as fast as possible; the default with the twin) or wall clock at "
                   "--rate-hz (the default, and the only clock, with serial-twin)")
    p.add_argument("--rate-hz", type=positive_float, default=4.0, help="rate of the wall clock (default 4)")
    p.add_argument("--backend", choices=get_args(Backend), default="fast", help="solver backend (default fast)")
    p.add_argument("--dataset", type=Path, default=None, help="data set file (default: the solver collects one)")
    p.add_argument("--data-seed", type=seed_arg, default=None,
                   help="noise seed of a collected data set (default 0; not with --dataset)")
    p.add_argument("--solve-deadline-s", type=positive_float, default=None,
                   help=f"the agent's deadline per solve, s (default: {UP_LOCKSTEP_DEADLINE_S:g} in lockstep, generous "
                   "so that it stays exact; on a wall clock the agent's default, which fits the period)")
    p.add_argument("--no-trainer", dest="trainer", action="store_false", help="do not start the trainer")
    p.add_argument("--out-dir", type=Path, default=None,
                   help="run directory, new or empty (default runs/up-<UTC time>)")
    p.add_argument("--plot", type=Path, default=None, help="tracking plot (default <run dir>/up.png)")
    p.add_argument("--start-timeout-s", type=positive_float, default=120.0,
                   help="how long services may take to start, s (default 120)")
    p.add_argument("--episode-timeout-s", type=positive_float, default=600.0,
                   help="how long the episode may take, s (default 600)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on the last line")
    p.set_defaults(func=cmd_up)
