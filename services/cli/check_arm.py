"""`etdeepc check-arm`: does the mocap see the arm move as the twin does? (the first session on the arm)

On a running deployment (plant and mocap alive; no episode running: the agent waits for one), it
resets the plant, then pulls each tendon alone by --pull-steps, holding home and the pull
--hold-s each on a --rate-hz clock, and compares the tip's displacements the mocap measured with
the twin's (:mod:`shared.hw.axis_check`): a wrong --natnet-axes is named with the one that
corrects it (give the mocap's mapping as --axes), displacements no mapping matches point at the
tendons' wiring or the arm's mounting, and their lengths at the size of a motor step.

Exit status: 0 the arm moves as the twin does; 1 it does not (the report says what is wrong); 2 bad
input, or a failed reset; 3 the plant or the mocap not alive, or no pose in time.
"""

from __future__ import annotations

import argparse
import logging
import time

from services.cli.options import emit_json, positive_float
from services.cli.remote import add_bus_options, open_session, timed_out, wait_for_service
from shared.arm.params import ArmParams
from shared.errors import InputError
from shared.hw.axis_check import AxisCheck, check_axes, measure_moves, predicted_moves, tendon_pulls
from shared.hw.natnet_pose import IDENTITY_AXES, axis_map
from shared.progress import progress_bar
from shared.remote_plant import PlantPorts, PlantTimeoutError, WallClockLink
from shared.topics import COMMAND, RESET, TIP

log = logging.getLogger(__name__)


def hold_steps(hold_s: float, rate_hz: float) -> tuple[int, int]:
    """Control steps of one hold (at least 2) and of its tail, the last quarter (at least 1),
    whose poses are averaged."""
    steps = max(2, round(hold_s * rate_hz))
    return steps, max(1, steps // 4)


def report(result: AxisCheck) -> str:
    """The measured and predicted displacements, one line a pull, then the verdict."""
    lines = ["pull  measured (mm)             twin (mm)                 angle (deg)  scale"]
    for i, (m, p, angle, scale) in enumerate(zip(result.measured_mm, result.predicted_mm, result.angles_deg,
                                                 result.scales, strict=True)):
        lines.append(f"{i + 1:<5} ({m[0]:6.2f}, {m[1]:6.2f}, {m[2]:5.2f})  ({p[0]:6.2f}, {p[1]:6.2f}, {p[2]:5.2f})"
                     f"  {angle:11.1f}  {scale:5.2f}")
    problems = result.problems()
    lines.append("the mocap sees the arm move as the twin does" if not problems else "not as the twin:")
    lines.extend(f"- {problem}" for problem in problems)
    return "\n".join(lines)


def cmd_check_arm(args: argparse.Namespace) -> int:
    """Pull each tendon alone and compare the tip's displacements with the twin's."""
    params = ArmParams()
    axes = axis_map(args.axes, "axes")  # bad input is named before any session is opened
    if not 0 < args.pull_steps <= params.actuator.max_abs_steps:
        raise InputError("pull_steps", f"{args.pull_steps:g} is outside (0, {params.actuator.max_abs_steps:g}] steps")
    pulls = tendon_pulls(args.pull_steps)
    hold, tail = hold_steps(args.hold_s, args.rate_hz)
    with open_session(args, args.wait_s) as bus:
        reset = bus.client(RESET, args.reset_timeout_s)
        tips, commands = bus.latest(TIP), bus.publisher(COMMAND)
        try:
            wait_for_service(bus, reset, "plant", args.wait_s, ["mocap"])
        except TimeoutError as exc:
            return timed_out(args.command, exc)
        if "agent" in bus.alive():
            log.warning("the agent is alive: an episode it runs meanwhile would fight these commands")
        link = WallClockLink(PlantPorts(reset=reset.call, send=commands.put, wait_pose=tips.recv_where),
                             episode=time.time_ns() // 1000, rate_hz=args.rate_hz,
                             pose_timeout_s=args.pose_timeout_s, steps=(2 * len(pulls) + 1) * hold)
        log.info("pulling each tendon by %g steps, holding %d steps at %g Hz (%.0f s in all)", args.pull_steps, hold,
                 args.rate_hz, (2 * len(pulls) + 1) * hold / args.rate_hz)
        bar = progress_bar((2 * len(pulls) + 1) * hold, "check-arm", "step")
        try:
            measured = measure_moves(link, pulls, hold, tail, on_step=lambda done, _total: bar.update(done - bar.n))
        except (TimeoutError, PlantTimeoutError) as exc:
            return timed_out(args.command, TimeoutError(str(exc)))
        finally:
            bar.close()
    result = check_axes(measured, predicted_moves(pulls, params), axes)
    if args.json:
        emit_json({"ok": not result.problems(), "problems": result.problems(), "axes": args.axes,
                   "corrected_axes": result.axes, "pull_steps": args.pull_steps, "hold_steps": hold,
                   "rate_hz": args.rate_hz, "measured_mm": result.measured_mm.tolist(),
                   "predicted_mm": result.predicted_mm.tolist(), "angles_deg": result.angles_deg.tolist(),
                   "scales": result.scales.tolist()})
    else:
        print(report(result))
    return 1 if result.problems() else 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `check-arm`."""
    p = sub.add_parser("check-arm", help="pull each tendon alone: does the mocap see the arm move as the twin does?",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pull-steps", type=float, default=400.0,
                   help="how far each tendon is pulled, steps (default 400: about 10 mm sideways on the twin)")
    p.add_argument("--hold-s", type=positive_float, default=6.0,
                   help="how long home and each pull are held, s (default 6); longer than the steppers take for "
                        "a pull (4 s for 400 steps at the firmware's 100 steps/s); the last quarter is averaged")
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
