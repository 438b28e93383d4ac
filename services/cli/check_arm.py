"""`etdeepc check-arm`: does the mocap see the arm move as the twin does? (the first session on the arm)

With the plant and the mocap running and nothing else driving the plant (start the agent after
it, or let no episode run), it resets the plant, then pulls each tendon alone by --pull-steps,
holding home and the pull --hold-s each on a --rate-hz clock, and compares the tip's
displacements the mocap measured with the twin's (:mod:`shared.hw.axis_check`): a wrong
--natnet-axes is named with the one that corrects it (give the mocap's mapping as --axes),
displacements that no rotation of the axes matches point at the tendons' wiring or the arm's
mounting, and their lengths at the size of a motor step. The arm is sent home at the end, and
when the check is interrupted or fails.

Exit status: 0 the arm moves as the twin does; 1 it does not (the report says what is wrong); 2
bad input, another client driving the plant, a reset refused, or no router; 3 the plant or the
mocap not alive, or no reset answer or fresh pose in time.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable

from services.cli.options import emit_json, positive_float
from services.cli.remote import add_bus_options, call, open_session, timed_out, wait_for_service
from shared.arm.params import ArmParams
from shared.bus import Client, Subscription
from shared.errors import EtdeepcError, InputError
from shared.hw.arduino import ACCEL_STEPS_S2, MAX_SPEED_STEPS_S, move_time
from shared.hw.axis_check import ArmCheckError, AxisCheck, check_axes, check_pulls, measure_moves, predicted_moves
from shared.hw.natnet_pose import IDENTITY_AXES, axis_map
from shared.messages import ArmState, ResetRequest
from shared.progress import progress_bar
from shared.remote_plant import PlantPorts, PlantTimeoutError, WallClockLink
from shared.topics import COMMAND, RESET, STATE, TIP

log = logging.getLogger(__name__)
SETTLE_S = 0.5  # default time after a move, before the averaged last quarter of its hold: the arm comes to rest, s
BUSY_WINDOW_S = 1.0  # how long the plant's states are watched for another client's commands, s
HOME_WAIT_S = 2.0  # how much longer than a pull's move an interrupted check waits for its homing reset, s


def hold_steps(pull_steps: float, rate_hz: float, speed_steps_s: float, accel_steps_s2: float,
               hold_s: float | None = None, settle_s: float = SETTLE_S) -> tuple[int, int]:
    """Control steps of one hold and of its tail (the last quarter, at least 1), whose poses are
    averaged: ``hold_s`` at ``rate_hz``, or by default the fewest that let a ``pull_steps`` move at
    the steppers' speed and acceleration end ``settle_s`` before the tail. A ``hold_s`` too short
    for that is an :class:`InputError` naming ``hold_s``."""
    needed_s = move_time(pull_steps, speed_steps_s, accel_steps_s2) + settle_s

    def split(steps: int) -> tuple[int, int]:
        return steps, max(1, steps // 4)

    if hold_s is None:
        steps = 2
        while (steps - split(steps)[1]) / rate_hz < needed_s:
            steps += 1
        return split(steps)
    steps, tail = split(max(2, round(hold_s * rate_hz)))
    if (before := (steps - tail) / rate_hz) < needed_s:
        raise InputError("hold_s", f"{hold_s:g} s leaves {before:.2f} s before the averaged last quarter, less than "
                                   f"the {needed_s - settle_s:.2f} s a {pull_steps:g}-step move takes at "
                                   f"{speed_steps_s:g} steps/s and {accel_steps_s2:g} steps/s^2, and {settle_s:g} s to "
                                   "settle; hold longer, or give the steppers' limits")
    return steps, tail


class PlantWatch:
    """The plant's states, to tell whether a client other than this check drives the plant."""

    def __init__(self, states: Subscription[ArmState]) -> None:
        self.states = states
        self.episode: int | None = None  # this check's, once its reset is answered
        self.taken = False  # another client's state came since: the plant is no longer this check's

    def busy(self, window_s: float) -> ArmState | None:
        """A state showing that commands or resets moved the plant within ``window_s`` s, or None.
        (An idle plant on a wall clock repeats its last state: the same episode and step.)"""
        deadline, first = time.monotonic() + window_s, None
        while (left := deadline - time.monotonic()) > 0:
            state = self.states.recv(left)
            if state is None:
                break
            if first is None:
                first = state
            elif (state.episode, state.step) != (first.episode, first.step):
                return state
        return None

    def reset(self, ask: Callable[[ResetRequest], ArmState], request: ResetRequest) -> ArmState:
        """The reset of this check's episode (asked with ``ask``); the states published before its
        answer are dropped."""
        answer = ask(request)
        while self.states.recv(0.0) is not None:
            pass
        self.episode = request.episode
        return answer

    def check(self) -> None:
        """Raise :class:`EtdeepcError` if a state of another episode came since the reset."""
        while (state := self.states.recv(0.0)) is not None:
            if state.episode != self.episode:
                self.taken = True
                raise EtdeepcError(f"another client took the plant (its episode {state.episode}, step {state.step}): "
                                   "let nothing else drive it during the check")


def home_now(reset: Client[ResetRequest, ArmState], episode: int) -> None:
    """Reset the plant (a reset homes the arm, and leaves the plant's watchdog nothing to guard),
    waiting as long as ``reset``'s timeout for its answer."""
    try:
        reset.call(ResetRequest(episode=episode))
        log.info("sent the arm home")
    except (TimeoutError, EtdeepcError) as exc:
        log.warning("the plant did not answer the homing reset (%s); its watchdog (if on) homes the arm", exc)


def report(result: AxisCheck) -> str:
    """The measured and predicted displacements, one line a pull, then the verdict."""
    lines = ["pull  measured (mm)             twin (mm)                 turn (deg)*  scale"]
    for i, (m, p, turn, scale) in enumerate(zip(result.measured_mm, result.predicted_mm, result.turns_deg,
                                                result.scales, strict=True)):
        lines.append(f"{i + 1:<5} ({m[0]:6.2f}, {m[1]:6.2f}, {m[2]:5.2f})  ({p[0]:6.2f}, {p[1]:6.2f}, {p[2]:5.2f})"
                     f"  {turn:+11.1f}  {scale:5.2f}")
    lines.append(f"* sideways, from the twin's to the measured move under the best mapping ({result.axes})")
    problems = result.problems()
    lines.append("the mocap sees the arm move as the twin does" if not problems else "not as the twin:")
    lines.extend(f"- {problem}" for problem in problems)
    return "\n".join(lines)


def cmd_check_arm(args: argparse.Namespace) -> int:
    """Pull each tendon alone and compare the tip's displacements with the twin's."""
    params = ArmParams()
    axes = axis_map(args.axes, "axes")  # bad input is named before any session is opened
    pulls = check_pulls(args.pull_steps, params)
    hold, tail = hold_steps(args.pull_steps, args.rate_hz, args.stepper_speed_steps_s, args.stepper_accel_steps_s2,
                            args.hold_s, args.settle_s)
    total = (2 * len(pulls) + 1) * hold
    homing_s = move_time(args.pull_steps, args.stepper_speed_steps_s, args.stepper_accel_steps_s2) + HOME_WAIT_S
    with open_session(args, args.wait_s) as bus:
        reset = bus.client(RESET, args.reset_timeout_s)
        tips, commands, watch = bus.latest(TIP), bus.publisher(COMMAND), PlantWatch(bus.fifo(STATE))
        try:
            wait_for_service(bus, reset, "plant", args.wait_s, ["mocap"])
        except TimeoutError as exc:
            return timed_out(args.command, exc)
        if (state := watch.busy(BUSY_WINDOW_S)) is not None:
            raise EtdeepcError(f"{args.command}: the plant is being driven (episode {state.episode}, step "
                               f"{state.step}): wait for the episode to end, or check before starting the agent")
        ports = PlantPorts(reset=lambda request: watch.reset(lambda r: call(reset, r), request), send=commands.put,
                           wait_pose=tips.recv_where)  # a reset Ctrl-C can interrupt, watched
        link = WallClockLink(ports, episode=time.time_ns() // 1000, rate_hz=args.rate_hz,
                             pose_timeout_s=args.pose_timeout_s, steps=total)
        log.info("pulling each tendon by %g steps, holding %d steps at %g Hz (%.0f s in all)", args.pull_steps, hold,
                 args.rate_hz, total / args.rate_hz)
        bar, finished = progress_bar(total, "check-arm", "step"), False

        def on_step(done: int, _total: int) -> None:
            watch.check()
            bar.update(done - bar.n)

        try:
            measured = measure_moves(link, pulls, hold, tail, on_step=on_step)
            finished = True
        except (TimeoutError, PlantTimeoutError, ArmCheckError) as exc:
            return timed_out(args.command, TimeoutError(str(exc)))
        finally:
            bar.close()
            # interrupted or failed: home now, not when the plant's watchdog acts (if it is on); a plant
            # that another client took is left to it
            if not finished and link.t > 0 and not watch.taken:
                home_now(bus.client(RESET, homing_s), link.episode)
    result = check_axes(measured, predicted_moves(pulls, params), axes)
    if args.json:
        emit_json({"ok": not result.problems(), "problems": result.problems(), "axes": args.axes,
                   "corrected_axes": result.axes, "pull_steps": args.pull_steps, "hold_steps": hold,
                   "tail_steps": tail, "rate_hz": args.rate_hz, "measured_mm": result.measured_mm.tolist(),
                   "predicted_mm": result.predicted_mm.tolist(), "turns_deg": result.turns_deg.tolist(),
                   "scales": result.scales.tolist(), "rise_mm": result.rise_mm})
    else:
        print(report(result))
    return 1 if result.problems() else 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `check-arm`."""
    p = sub.add_parser("check-arm", help="pull each tendon alone: does the mocap see the arm move as the twin does?",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pull-steps", type=float, default=400.0,
                   help="how far each tendon is pulled, steps (default 400: about 10 mm sideways on the twin, and a "
                        "0.7 mm rise)")
    p.add_argument("--hold-s", type=positive_float, default=None,
                   help="how long home and each pull are held, s; the last quarter is averaged (default: long "
                        "enough for the move at the stepper limits, and --settle-s)")
    p.add_argument("--settle-s", type=positive_float, default=SETTLE_S,
                   help=f"how long the arm takes to come to rest after a move, s (default {SETTLE_S:g})")
    p.add_argument("--stepper-speed-steps-s", type=positive_float, default=MAX_SPEED_STEPS_S,
                   help=f"the steppers' top speed, for the holds, steps/s (default {MAX_SPEED_STEPS_S:g}, the "
                        "firmware's; as the plant's option)")
    p.add_argument("--stepper-accel-steps-s2", type=positive_float, default=ACCEL_STEPS_S2,
                   help=f"the steppers' acceleration, for the holds, steps/s^2 (default {ACCEL_STEPS_S2:g})")
    p.add_argument("--rate-hz", type=positive_float, default=4.0, help="the command clock, Hz (default 4)")
    p.add_argument("--axes", default=IDENTITY_AXES,
                   help=f"the mocap's --natnet-axes, so that a correction names the whole mapping (default "
                        f"{IDENTITY_AXES})")
    add_bus_options(p)
    p.add_argument("--wait-s", type=positive_float, default=10.0,
                   help="how long to wait for the router, the plant and the mocap, s (default 10)")
    p.add_argument("--reset-timeout-s", type=positive_float, default=60.0,
                   help="how long the plant's reset (homing) may take, s (default 60)")
    p.add_argument("--pose-timeout-s", type=positive_float, default=5.0,
                   help="how long without a tip pose the mocap is taken for gone, s (default 5)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_check_arm)

