"""An episode rebuilt from a recording: decisions and tip poses -> :class:`shared.episode.EpisodeLog`.

The rebuilt log gives the same metrics as the agent's own (the reward is recomputed from the
recorded reference, pose and delta_t with the episode's rho), and feeds the tracking plot.
"""

from __future__ import annotations

import numpy as np

from shared.codec import decode
from shared.episode import EpisodeLog
from shared.errors import EtdeepcError
from shared.messages import EpisodeSummary, TipPose, TriggerDecision
from shared.metrics import stage_reward
from shared.recording import Recording
from shared.topics import DECISION, EPISODE, TIP, split_key


def _decoded(recording: Recording, path: str, model: type) -> list:
    out = []
    for message in recording.messages:
        try:
            if split_key(message.key)[1] == path:
                out.append(decode(model, message.data, message.key, message.encoding))
        except EtdeepcError:
            continue  # a damaged or foreign message does not spoil the rest
    return out


def episodes_in(recording: Recording) -> list[int]:
    """Episode ids with at least one decision, in order of appearance."""
    return list(dict.fromkeys(d.episode for d in _decoded(recording, DECISION.path, TriggerDecision)))


def rebuild_episode(recording: Recording, episode: int | None = None,
                    rho: float | None = None) -> tuple[EpisodeLog, EpisodeSummary | None]:
    """The log of ``episode`` (default: the last one) and its summary message if recorded.

    ``rho`` defaults to the summary's, else 0.5. Each step takes its first recorded pose, the
    answer to its command (a wall-clock plant samples a held command again later, with the same
    step). Steps without a recorded pose end the log there; a log without step 0 is an error.
    """
    ids = episodes_in(recording)
    if not ids:
        raise EtdeepcError(f"{recording.path}: no agent decisions recorded")
    episode = ids[-1] if episode is None else episode
    if episode not in ids:
        raise EtdeepcError(f"{recording.path}: no episode {episode}; recorded: {ids}")
    decisions = {d.step: d for d in _decoded(recording, DECISION.path, TriggerDecision) if d.episode == episode}
    poses: dict[int, TipPose] = {}
    for pose in _decoded(recording, TIP.path, TipPose):
        if pose.episode == episode:
            poses.setdefault(pose.step, pose)
    summaries = [s for s in _decoded(recording, EPISODE.path, EpisodeSummary) if s.episode == episode]
    summary = summaries[-1] if summaries else None
    rho = rho if rho is not None else summary.rho if summary is not None else 0.5
    steps = 0
    while steps in decisions and steps in poses:
        steps += 1
    if steps == 0:
        missing = "decision" if 0 not in decisions else "tip pose"
        raise EtdeepcError(f"{recording.path}: episode {episode} has no {missing} of step 0 "
                           "(was the recording started during the episode?)")
    reference = np.array([decisions[t].ref_mm for t in range(steps)]).reshape(-1, 3)
    log = EpisodeLog(reference=reference)
    for t in range(steps):
        d, p = decisions[t], poses[t]
        y = np.array([p.x_mm, p.y_mm, p.z_mm])
        log.y_mm.append(y)
        log.commands.append(np.array(d.motor_steps))
        log.proposed.append(d.proposed)
        log.solved.append(d.solve)
        log.reasons.append(d.reason)
        log.solve_time_s.append(d.solve_time_s)
        log.rewards.append(stage_reward(np.asarray(d.ref_mm, dtype=float) - y, d.solve, rho))
        log.failures += d.solve_error is not None
    return log, summary
