"""`etdeepc mcap summary|plot FILE`: what a recording holds, and its tracking plot.

Both read a damaged file as far as its bytes allow and warn about what is damaged; neither
refuses it (the replay service does). ``summary`` says ``complete: false`` and lists the
damage; ``plot`` plots what could be rebuilt and says when the episode is cut short.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from services.cli.options import PLOT_SUFFIXES, check_reward_rho, emit_json, output_file
from shared.metrics import rmse_window

log = logging.getLogger(__name__)


def _warn_if_incomplete(path: Path, damage: Sequence[object], finished: bool, read: int) -> None:
    """Say when the recording at ``path`` (``read`` messages read) is damaged or unfinished."""
    if damage:
        more = f" (and {len(damage) - 1} more damaged places)" if len(damage) > 1 else ""
        log.warning("%s is damaged: %s%s; showing its %d readable messages", path, damage[0], more, read)
    elif not finished:
        log.warning("%s is unfinished (recorder killed?): showing its %d readable messages", path, read)


def _state(record: dict) -> str:
    if record["damaged"]:
        return " (damaged file)"
    if not record["finished"]:
        return " (unfinished file)"
    return " (some messages do not decode)" if record["undecodable"] else ""


def cmd_summary(args: argparse.Namespace) -> int:
    """Messages per key, duration and the episodes of a recording."""
    from shared.recording import Tally, decoded_metadata, summarize
    from shared.recording_read import read_recording

    tally = Tally()  # the messages are counted as they are read, not kept
    recording = read_recording(args.file, tally.add)
    _warn_if_incomplete(args.file, recording.damage, recording.finished, tally.per_key.total())
    record = summarize(recording, tally) | {"episodes": list(tally.episodes), "unsummarised": tally.unsummarised(),
                                            "metadata": decoded_metadata(recording)}
    if record["unsummarised"]:
        log.warning("%s: episode(s) %s have no summary: the recording holds only their start (stopped during "
                    "them?)", args.file, ", ".join(map(str, record["unsummarised"])))
    if record["undecodable"]:
        total = sum(record["undecodable"].values())
        log.warning("%s: %d %s not decode (damaged payloads?): %s", args.file, total,
                    "message does" if total == 1 else "messages do",
                    ", ".join(f"{n} on {key}" for key, n in record["undecodable"].items()))
    if record["unverified"]:
        log.warning("%s: %d messages come from chunks that fail their CRC check; they may differ from what was "
                    "recorded", args.file, sum(record["unverified"].values()))
    if args.json:
        emit_json(record)
        return 0
    print(f"{record['path']}: {record['messages']} messages over {record['duration_s']:.3f} s{_state(record)}")
    missing = record["missing"] or {}
    for key, count in record["per_key"].items():
        notes = [f"{n} {what}" for n, what in ((record["undecodable"].get(key, 0), "undecodable"),
                                               (record["unverified"].get(key, 0), "unverified"),
                                               (missing.get(key, 0), "missing")) if n]
        print(f"  {count:8d}  {key}{'  (' + ', '.join(notes) + ')' if notes else ''}")
    for key in sorted(set(missing) - set(record["per_key"])):
        print(f"  {0:8d}  {key}  ({missing[key]} missing)")
    if record["episodes"]:
        cut = set(record["unsummarised"])
        print(f"episodes: {', '.join(f'{e} (no summary)' if e in cut else str(e) for e in record['episodes'])}")
    for damage in record["damaged"]:
        print(f"damaged at {damage}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    """Tracking plot of one recorded episode (default: the last), with its metrics."""
    from services.cli.plots import plot_episodes
    from shared.recorded_episode import rebuild

    if args.rho is not None:
        check_reward_rho(args.rho)
    out = output_file(args.out or args.file.with_suffix(".png"), "out", PLOT_SUFFIXES)
    rebuilt = rebuild(args.file, args.episode, args.rho)  # the file is read twice, its messages not held
    _warn_if_incomplete(args.file, rebuilt.damaged, rebuilt.finished, rebuilt.read)
    problems = rebuilt.problems()
    for problem in problems:
        log.warning("%s: %s", args.file, problem)
    name = rebuilt.summary.policy if rebuilt.summary is not None else "recorded"
    cut = "" if rebuilt.complete else f" (steps 0-{rebuilt.steps - 1} only)"
    plot_episodes({name: rebuilt.log}, out, f"{args.file.name}: {name}{cut}")
    metrics = rebuilt.log.metrics()
    if args.json:
        emit_json({"plot": str(out), **metrics, "episode": rebuilt.episode, "episode_complete": rebuilt.complete,
                   "problems": problems, "damaged": rebuilt.damaged})
    else:
        of = f" of {rebuilt.summary.steps}" if rebuilt.summary is not None and not rebuilt.complete else ""
        print(f"plot: {out} (RMSE {metrics['rmse_mm']:.4f} mm over the last {rmse_window(metrics['steps'])} steps, "
              f"trigger rate {metrics['trigger_rate']:.3f}, {metrics['steps']}{of} steps)")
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
