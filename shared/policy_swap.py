"""A trigger policy that a running agent can replace without a restart.

A new policy file is validated first (readable, SHA-256 as announced, loads, answers a probe
observation with a 0/1 action); only then is it queued, and the swap happens at the start of the
next step, where the new policy is reseeded with the episode's seed. A bad file leaves the old
policy in place.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.policy_spec import parse_policy
from shared.trigger.policies import TriggerPolicy

PROBE = np.zeros(6)  # an observation at zero error: every valid policy answers it


@dataclass(frozen=True)
class Offer:
    """Outcome of offering a policy file."""

    path: str
    accepted: bool
    reason: str | None


def sha256_of(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class SwitchablePolicy:
    """Delegates to the active policy; :meth:`offer` queues a validated replacement.

    Args:
        policy: the policy to start with.
        load: turns a policy file path into a policy (default :func:`parse_policy`).
    """

    def __init__(self, policy: TriggerPolicy, load: Callable[[str], TriggerPolicy] = parse_policy) -> None:
        self._active = policy
        self._pending: TriggerPolicy | None = None
        self._lock = threading.Lock()
        self._load = load
        self._seed: int | None = None
        self._sets = 0  # calls of set(): an offer begun before one is superseded by it

    @property
    def name(self) -> str:
        """Name of the policy in use."""
        return self._active.name

    @property
    def next_name(self) -> str:
        """Name of the policy the next step will use (the pending one, if any)."""
        pending = self._pending
        return (pending or self._active).name

    def set(self, policy: TriggerPolicy) -> None:
        """Use ``policy`` from now on (between episodes); an offer pending or under way is dropped."""
        with self._lock:
            self._active, self._pending = policy, None
            self._sets += 1

    def reset(self, seed: int | None) -> None:
        """Start an episode with the active policy."""
        self._seed = seed
        self._active.reset(seed)

    def propose(self, observation: np.ndarray) -> bool:
        """Swap in a pending policy (reseeded with the episode's seed), then ask the active one."""
        if self._pending is not None:
            with self._lock:
                swapped, self._pending = self._pending, None
            if swapped is not None:
                swapped.reset(self._seed)  # the probe drew from its sampler; start it as the episode says
                self._active = swapped
        return self._active.propose(observation)

    def offer(self, path: str, sha256: str | None = None) -> Offer:
        """Validate the file at ``path``; queue it when it is good and no :meth:`set` came meanwhile.
        Never raises."""
        sets = self._sets
        file = Path(path)
        try:
            if not file.is_file():  # raises on a name the OS refuses to look up (too long)
                return Offer(path, False, "no such file")
            if sha256 is not None and sha256_of(file) != sha256:
                return Offer(path, False, "SHA-256 differs from the announcement (incomplete or altered file)")
            policy = self._load(str(file))
            action = policy.propose(PROBE)
            if action not in (0, 1):  # bool is an int
                return Offer(path, False, f"probe action {action!r} is not 0/1")
        except Exception as exc:  # any failure to load means: keep the old policy
            return Offer(path, False, f"{type(exc).__name__}: {exc}")
        with self._lock:
            if self._sets != sets:
                return Offer(path, False, f"superseded: {self._active.name} was set while the file was checked")
            self._pending = policy
        return Offer(path, True, None)
