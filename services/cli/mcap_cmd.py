"""`etdeepc mcap summary|plot FILE`: what a recording holds, and its tracking plot."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from services.cli.options import PLOT_SUFFIXES, check_reward_rho, emit_json, output_file
from shared.metrics import rmse_window

log = logging.getLogger(__name__)


def _recording(path: Path):
    from shared.recording import read_recording

    recording = read_recording(path)
    if not recording.complete:
        log.warning("%s is unfinished (recorder killed?): showing its %d readable messages", path,
                    len(recording.messages))
    return recording


def cmd_summary(args: argparse.Namespace) -> int:
    """Messages per key, duration and the episodes of a recording."""
    from shared.recorded_episode import episodes_in
    from shared.recording import summarize

    recording = _recording(args.file)
    record = summarize(recording) | {"episodes": episodes_in(recording), "metadata": recording.metadata}
    if args.json:
        emit_json(record)
        return 0
    print(f"{record['path']}: {record['messages']} messages over {record['duration_s']:.3f} s"
          f"{'' if record['complete'] else ' (unfinished file)'}")
    for key, count in record["per_key"].items():
        print(f"  {count:8d}  {key}")
    if record["episodes"]:
        print(f"episodes: {', '.join(str(e) for e in record['episodes'])}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    """Tracking plot of one recorded episode (default: the last), with its metrics."""
    from services.cli.plots import plot_episodes
    from shared.recorded_episode import rebuild_episode

    if args.rho is not None:
        check_reward_rho(args.rho)
    out = output_file(args.out or args.file.with_suffix(".png"), "out", PLOT_SUFFIXES)
    recording = _recording(args.file)
    log_, summary = rebuild_episode(recording, args.episode, args.rho)
    name = summary.policy if summary is not None else "recorded"
    plot_episodes({name: log_}, out, f"{args.file.name}: {name}")
    metrics = log_.metrics()
    if args.json:
        emit_json({"plot": str(out), **metrics})
    else:
        print(f"plot: {out} (RMSE {metrics['rmse_mm']:.4f} mm over the last {rmse_window(metrics['steps'])} steps, "
              f"trigger rate {metrics['trigger_rate']:.3f}, {metrics['steps']} steps)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `mcap` and its two actions."""
    mcap = sub.add_parser("mcap", help="inspect and plot MCAP recordings", description=__doc__)
    actions = mcap.add_subparsers(dest="action", required=True, metavar="ACTION")
    p = actions.add_parser("summary", help="messages per key and duration", description=cmd_summary.__doc__)
    p.add_argument("file", type=Path, help="the .mcap recording")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_summary)
    p = actions.add_parser("plot", help="tracking plot from a recording", description=cmd_plot.__doc__)
    p.add_argument("file", type=Path, help="the .mcap recording")
    p.add_argument("--out", type=Path, default=None,
                   help="plot to write, .png, .pdf or .svg (default: a PNG next to the recording)")
    p.add_argument("--episode", type=int, default=None, help="episode id (default: the last recorded)")
    p.add_argument("--rho", type=float, default=None, help="rho of the return (default: the episode's)")
    p.add_argument("--json", action="store_true", help="print the plot path and metrics as JSON")
    p.set_defaults(func=cmd_plot)
