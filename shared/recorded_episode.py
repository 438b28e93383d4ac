"""An episode rebuilt from a recording: decisions and tip poses -> :class:`shared.episode.EpisodeLog`.

The rebuilt log gives the same metrics as the agent's own (the reward is recomputed from the
recorded reference, pose and delta_t with the episode's rho), and feeds the tracking plot.
What the recording lacks is said, not hidden: messages that do not decode are counted, and an
episode whose log stops before its end says why (see :meth:`RebuiltEpisode.problems`).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.codec import decode
from shared.episode import EpisodeLog
from shared.errors import EtdeepcError
from shared.messages import EpisodeSummary, TipPose, TriggerDecision
from shared.metrics import stage_reward
from shared.recording_read import RecordedMessage, Recording, read_recording
from shared.topics import DECISION, EPISODE, TIP, split_key

AGENT_MODELS = {DECISION.path: TriggerDecision, TIP.path: TipPose, EPISODE.path: EpisodeSummary}


class _Gathered:
    """What the rebuild of ``episode`` takes from a recording, gathered one message at a time in
    file order (:meth:`add`), so that a file need not be held: the episode ids of the decisions,
    and of ``episode`` (None: the ids only) its decisions, the pose of each step and its summary.

    Decision, tip pose and summary messages of any episode that do not decode are counted per key
    in ``undecodable``, those decoded from a chunk that fails its CRC check in ``unverified``.
    """

    def __init__(self, episode: int | None) -> None:
        self.episode = episode
        self.read = 0  # messages given
        self.ids: dict[int, None] = {}
        self.decisions: dict[int, TriggerDecision] = {}
        self.poses: dict[int, TipPose] = {}
        self.summary: EpisodeSummary | None = None
        self.undecodable: collections.Counter[str] = collections.Counter()
        self.unverified: collections.Counter[str] = collections.Counter()

    def add(self, message: RecordedMessage) -> None:
        """Take ``message`` into account (see the class docstring and :func:`rebuild`)."""
        self.read += 1
        try:
            path = split_key(message.key)[1]
        except EtdeepcError:
            return  # a key outside softarm/<arm>/...: not one of the agent's
        if (model := AGENT_MODELS.get(path)) is None or (self.episode is None and model is not TriggerDecision):
            return
        try:
            decoded = decode(model, message.data, message.key, message.encoding)
        except EtdeepcError:
            self.undecodable[message.key] += 1  # a damaged message does not spoil the rest, but it is counted
            return
        if not message.intact:
            self.unverified[message.key] += 1
        if isinstance(decoded, TriggerDecision):
            self.ids.setdefault(decoded.episode)
        if self.episode is None or decoded.episode != self.episode:
            return
        if isinstance(decoded, TriggerDecision):
            self.decisions[decoded.step] = decoded
        elif isinstance(decoded, EpisodeSummary):
            self.summary = decoded
        elif decoded.source == "natnet":
            if self.summary is None:  # after the summary: the arm held or homed
                self.poses[decoded.step] = decoded
        else:
            self.poses.setdefault(decoded.step, decoded)


def _gather(source: Recording | Path, episode: int | None) -> tuple[_Gathered, Recording]:
    """:class:`_Gathered` of ``source``: a recording's messages, or a file's, read without holding them."""
    gathered = _Gathered(episode)
    if isinstance(source, Recording):
        for message in source.messages:
            gathered.add(message)
        return gathered, source
    return gathered, read_recording(source, gathered.add)


def episodes_in(recording: Recording) -> list[int]:
    """Episode ids with at least one decision, in order of appearance."""
    return list(_gather(recording, None)[0].ids)


@dataclass(frozen=True)
class RebuiltEpisode:
    """The log of one recorded episode and how much of the episode the recording held.

    Attributes:
        episode: the episode id.
        log: steps 0 .. ``len(log.y_mm)`` - 1, each with its decision and tip pose.
        summary: the episode's summary message, if recorded (it is sent after the last step).
        last_step: the largest step any decision or pose of the episode names.
        missing: what step ``len(log.y_mm)`` lacks ("decision" or "tip pose"), None if nothing
            of a later step was recorded either.
        undecodable: decision, tip pose and summary messages that do not decode, per key (of any
            episode: a damaged message names no episode one can trust).
        unverified: those that decode but come from a chunk that fails its CRC check, per key (of
            any episode): their values may differ from those recorded.
        damaged: the recording's damage, as text (see :class:`shared.recording_read.Damage`).
        finished: whether the recording is a finished file.
        read: messages the recording held (readable ones, of every key).
    """

    episode: int
    log: EpisodeLog
    summary: EpisodeSummary | None
    last_step: int
    missing: str | None
    undecodable: dict[str, int] = field(default_factory=dict)
    unverified: dict[str, int] = field(default_factory=dict)
    damaged: list[str] = field(default_factory=list)
    finished: bool = True
    read: int = 0

    @property
    def steps(self) -> int:
        """Steps in the log."""
        return len(self.log.y_mm)

    @property
    def complete(self) -> bool:
        """The episode's summary was recorded and the log holds every one of its steps."""
        return self.summary is not None and self.steps == self.summary.steps

    def problems(self) -> list[str]:
        """What a reader of the plot and metrics must know beyond the file's damage (``damaged``), one
        sentence each; empty for a whole episode."""
        out = []
        if self.undecodable:
            counts = ", ".join(f"{n} on {key}" for key, n in self.undecodable.items())
            total = sum(self.undecodable.values())
            out.append(f"{total} {'message does' if total == 1 else 'messages do'} not decode ({counts})")
        if self.unverified:
            counts = ", ".join(f"{n} on {key}" for key, n in self.unverified.items())
            out.append(f"{sum(self.unverified.values())} decoded messages come from chunks that fail their CRC "
                       f"check, so their values may differ from those recorded ({counts})")
        of = f" of {self.summary.steps}" if self.summary is not None else ""
        cover = f"the log covers steps 0-{self.steps - 1}{of}"
        if self.missing is not None:
            cause = "damaged or lost messages" if self.undecodable or self.damaged else "lost messages"
            out.append(f"episode {self.episode} is cut short: step {self.steps} has no {self.missing} although "
                       f"step {self.last_step} was recorded ({cause}); {cover}")
        elif self.summary is None:
            end = "the recording ends" if self.finished else "the file ends (recorder killed?)"
            out.append(f"episode {self.episode} has no summary: {end} during the episode; {cover}")
        elif not self.complete:
            out.append(f"episode {self.episode}: its last steps were not recorded; {cover}")
        return out


def rebuild(source: Recording | Path, episode: int | None = None, rho: float | None = None) -> RebuiltEpisode:
    """Rebuild ``episode`` (default: the last one) of a recording, or of the file ``source`` (read
    twice, holding only the episode's steps), and say what the recording lacks of it.

    ``rho`` defaults to the summary's, else 0.5. Each step takes its first recorded pose, the
    answer to its command (a wall-clock plant samples a held command again later, with the same
    step), or, from a streaming mocap (NatNet, which labels every frame with the last step the
    plant applied), its last before the next step's or, for the last step, before the episode's
    summary: the arm as it stood when the next command came (the first is the arm setting off; the
    frames after the summary hold the arm after the episode). The first step without a decodable
    decision or pose ends the log; a log without step 0 is an error.
    """
    found, recording = _gather(source, None)
    ids = list(found.ids)
    if not ids:
        damaged = f" (the file is damaged: {recording.damage[0]})" if recording.damage else ""
        raise EtdeepcError(f"{recording.path}: no agent decisions recorded{damaged}")
    episode = ids[-1] if episode is None else episode
    if episode not in ids:
        raise EtdeepcError(f"{recording.path}: no episode {episode}; recorded: {ids}")
    gathered, recording = _gather(source, episode)
    decisions, poses, summary = gathered.decisions, gathered.poses, gathered.summary
    rho = rho if rho is not None else summary.rho if summary is not None else 0.5
    steps = 0
    while steps in decisions and steps in poses:
        steps += 1
    lacks = "decision" if steps not in decisions else "tip pose"
    if steps == 0:
        raise EtdeepcError(f"{recording.path}: episode {episode} has no {lacks} of step 0 "
                           "(was the recording started during the episode?)")
    last_step = max(max(decisions), max(poses))
    reference = np.array([decisions[t].ref_mm for t in range(steps)]).reshape(-1, 3)
    log = EpisodeLog(reference=reference)
    for t in range(steps):
        d, p = decisions[t], poses[t]
        y = np.array([p.x_mm, p.y_mm, p.z_mm])
        log.append(y, np.array(d.motor_steps), d.proposed, d.solve, d.reason, d.solve_time_s,
                   stage_reward(np.asarray(d.ref_mm, dtype=float) - y, d.solve, rho), d.solve_error is not None)
    return RebuiltEpisode(episode, log, summary, last_step, lacks if last_step > steps else None,
                          dict(sorted(gathered.undecodable.items())), dict(sorted(gathered.unverified.items())),
                          [str(d) for d in recording.damage], recording.finished, gathered.read)


def rebuild_episode(source: Recording | Path, episode: int | None = None,
                    rho: float | None = None) -> tuple[EpisodeLog, EpisodeSummary | None]:
    """The log of ``episode`` (default: the last one) and its summary message if recorded; see
    :func:`rebuild`, which also says what the recording lacks of the episode."""
    rebuilt = rebuild(source, episode, rho)
    return rebuilt.log, rebuilt.summary
