"""Policy files: an SB3 ``.zip`` with an ``etdeepc.json`` entry describing how to run it.

The entry records the algorithm, rho, the environment settings and, when the policy was
trained with normalisation, the nominal observation scales, so a loaded policy sees exactly the
observations it was trained on. SB3's loader ignores the extra entry.
"""

from __future__ import annotations

import json
import math
import re
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import InputError
from shared.rl.network import DenseNet, dense_net
from shared.rl.normalisation import Scales
from shared.trigger.policies import LearnedPolicy

FORMAT = "etdeepc-policy/1"
TIE_FLOOR = 1e-5  # below this logit gap (or draw-probability gap) torch decides even if the bound is smaller
META_ENTRY = "etdeepc.json"


def save_policy(model, path: Path, meta: dict[str, Any]) -> Path:
    """Write ``model`` to ``path`` (.zip) with the metadata entry; atomic (written aside, then renamed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    part = path.with_name(path.stem + ".part.zip")
    model.save(part)
    with zipfile.ZipFile(part, "a") as archive:
        archive.writestr(META_ENTRY, json.dumps({"format": FORMAT, **meta}, indent=2, default=str))
    part.replace(path)
    return path


def read_meta(path: Path) -> dict[str, Any]:
    """The metadata entry of a policy file; :class:`InputError` naming the file when absent or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), "no such policy file")
    try:
        with zipfile.ZipFile(path) as archive:
            meta = json.loads(archive.read(META_ENTRY))
    except zipfile.BadZipFile:
        raise InputError(str(path), "not a policy file (not a zip archive)") from None
    except KeyError:
        raise InputError(str(path), f"not an etdeepc policy file (no {META_ENTRY} entry)") from None
    except (OSError, ValueError) as exc:
        raise InputError(str(path), f"unreadable policy file ({exc})") from None
    if not isinstance(meta, dict):
        raise InputError(str(path), f"not an etdeepc policy file ({META_ENTRY} holds no JSON object)")
    if meta.get("format") != FORMAT:
        raise InputError(str(path), f"policy format {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def load_model(path: Path):
    """(SB3 model on CPU, metadata) of a policy file; checks it acts on our 6-D observation with 2 actions."""
    from gymnasium import spaces

    from shared.rl.agents import ALGO_CLASSES

    meta = read_meta(path)
    algo = meta.get("algo")
    if algo not in ALGO_CLASSES:
        raise InputError(str(path), f"unknown algorithm {algo!r} in the policy file")
    try:
        model = ALGO_CLASSES[algo].load(path, device="cpu")
    except Exception as exc:  # SB3 raises many types for a damaged or foreign archive
        why = " ".join(str(exc).split())  # torch's state-dict errors run over many lines
        if found := re.search(r"WeightsUnpickler error: (.*?)(?: Check the documentation|$)", why):
            # not torch's advice around it, to load without weights_only: that would unpickle an untrusted file
            why = f"its weights are not plain tensors ({found.group(1).rstrip('.')}); such a file is never unpickled"
        why = why if len(why) <= 240 else why[:240] + "..."
        raise InputError(str(path), f"cannot load the {algo} policy ({type(exc).__name__}: {why})") from None
    obs, act = model.observation_space, model.action_space
    if not (isinstance(obs, spaces.Box) and obs.shape == (6,) and isinstance(act, spaces.Discrete) and act.n == 2):
        raise InputError(str(path), f"incompatible policy: observation {obs}, action {act}; "
                                    "expected a (6,) box and 2 discrete actions")
    _check_normalisation(path, meta, obs)
    return model, meta


def _check_normalisation(path: Path, meta: dict[str, Any], obs) -> None:
    """A policy file's environment settings, scales and observation box must agree: a network trained on
    scaled observations (a box of +-clip) must not be fed raw mm (a box of +-1000 mm), nor the reverse."""
    from shared.rl.env import RAW_BOUND_MM

    if meta.get("env") is None:
        return  # no environment settings recorded: nothing to compare the scales with
    try:
        normalised, clip = normalisation_of(meta)
    except InputError as exc:
        raise InputError(str(path), f"inconsistent policy file: {exc}") from None
    if normalised != (meta.get("scales") is not None):
        raise InputError(str(path), f"inconsistent policy file: normalisation is {'on' if normalised else 'off'} "
                                    f"but it {'has no' if normalised else 'has'} observation scales")
    bound = clip if normalised else RAW_BOUND_MM
    if not (np.allclose(obs.high, bound) and np.allclose(obs.low, -bound)):
        raise InputError(str(path), f"inconsistent policy file: observation box {obs} for "
                                    f"{'normalised (+-clip)' if normalised else 'raw (+-1000 mm)'} observations")


def normalisation_of(meta: dict[str, Any]) -> tuple[bool, float]:
    """(enabled, clip) of the normalisation in a policy file's environment settings (off, the default clip,
    when none are recorded); :class:`InputError` naming ``env`` or ``normalisation`` for a malformed block."""
    from shared.rl.config import NormalisationConfig

    env = meta.get("env") or {}
    if not isinstance(env, dict):
        raise InputError("env", f"malformed environment settings {env!r}")
    norm = env.get("normalisation") or {}
    if not isinstance(norm, dict):
        raise InputError("normalisation", f"malformed settings {norm!r}")
    enabled, clip = norm.get("enabled", False), norm.get("clip", NormalisationConfig().clip)
    if not (isinstance(enabled, bool) and isinstance(clip, int | float) and not isinstance(clip, bool)
            and math.isfinite(clip) and clip > 0):
        raise InputError("normalisation", f"malformed settings {norm!r} (enabled: true or false; "
                                          "clip: a finite number > 0)")
    return enabled, float(clip)


def scales_of(meta: dict[str, Any]) -> Scales | None:
    """Nominal observation scales stored with a normalised policy; :class:`InputError` for malformed ones."""
    raw = meta.get("scales")
    if raw is None:
        return None
    try:
        scales = Scales(**raw)
        values = np.array([scales.error_mm, scales.delta_mm, scales.stage_cost], dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError("scales", f"malformed observation scales {raw!r} ({exc})") from None
    if not (np.all(np.isfinite(values)) and np.all(values > 0)):
        raise InputError("scales", f"observation scales must be finite and > 0, got {raw!r}")
    return scales


def greedy_act(model, scales: Scales | None = None, clip: float = 10.0) -> Callable[[np.ndarray], int]:
    """obs (6,) raw mm -> greedy action in {0, 1}: argmax of the logits (PPO, A2C) or of Q (DQN)."""
    return NetworkActor(model, scales, clip).act


def decision_head(policy) -> DenseNet | None:
    """The numpy twin of the layers that map an observation to the action logits (actor-critic
    policies) or Q values (DQN); None for an architecture it does not know."""
    if hasattr(policy, "action_net"):
        return dense_net(policy.pi_features_extractor, policy.mlp_extractor.policy_net, policy.action_net)
    if hasattr(policy, "q_net"):
        return dense_net(policy.q_net.features_extractor, policy.q_net.q_net)
    return None


class NetworkActor:
    """Runs a trained network on raw observations, greedily or by sampling a tempered softmax.

    Args:
        model: SB3 model (PPO, A2C or DQN).
        scales: observation scales of a normalised policy.
        clip: clip of normalised observations.
        temperature: None for greedy actions; T > 0 samples from softmax(logits / T) (actor-critic
            policies only), seeded per episode by :meth:`reseed`.

    The network runs as float64 numpy (:mod:`shared.rl.network`, a tenth of torch's cost). Where
    float32 rounding could change the action (logits within the rounding bound of a tie, or a
    sampling draw within it of the action probability), torch decides, so every action is the
    one ``model.predict(obs, deterministic=True)`` (or the tempered draw) gives. ``torch_calls``
    counts those.
    """

    def __init__(self, model, scales: Scales | None = None, clip: float = 10.0,
                 temperature: float | None = None) -> None:
        from shared.rl.split_rate import SplitRatePolicy

        self.policy = model.policy
        self.policy.set_training_mode(False)
        self.scales, self.clip = scales, clip
        self.lean = isinstance(self.policy, SplitRatePolicy) and self.policy.fast_rollout
        if temperature is not None and not (temperature > 0 and hasattr(self.policy, "action_net")):
            raise InputError("eval_temperature", f"{temperature!r}: sampling needs T > 0 and an actor-critic policy")
        self.temperature = temperature
        self.head = decision_head(self.policy)
        self.torch_calls = 0
        self.rng = np.random.default_rng(0)

    def reseed(self, seed: int | None) -> None:
        """Seed the action sampler (episode start)."""
        self.rng = np.random.default_rng(seed)

    def act(self, observation: np.ndarray) -> int:
        """Action in {0, 1} for a raw observation (6,) in mm."""
        obs = np.asarray(observation, dtype=np.float64)
        if self.scales is not None:
            obs = self.scales.observation(obs, self.clip)
        if self.temperature is None:
            if self.head is not None:
                z, bound = self.head.forward(obs)
                if abs(z[1] - z[0]) > max(bound[0] + bound[1], TIE_FLOOR):
                    return int(z[1] > z[0])
            return self._torch_greedy(obs)
        draw = self.rng.random()
        if self.head is not None:
            z, bound = self.head.forward(obs)
            p_one = 1.0 / (1.0 + np.exp((z[0] - z[1]) / self.temperature))
            if abs(draw - p_one) > (bound[0] + bound[1]) / (4 * self.temperature) + TIE_FLOOR:
                return int(draw < p_one)  # dp/dz <= 1 / (4 T)
        return int(draw < self._torch_p_one(obs))

    def _tensor(self, obs: np.ndarray):
        import torch as th

        self.torch_calls += 1
        return th.as_tensor(obs, dtype=th.float32).reshape(1, -1)

    def _torch_greedy(self, obs: np.ndarray) -> int:
        import torch as th

        tensor = self._tensor(obs)
        with th.no_grad():
            action = self.policy(tensor, deterministic=True)[0] if self.lean else \
                self.policy._predict(tensor, deterministic=True)
        return int(action[0])

    def _torch_p_one(self, obs: np.ndarray) -> float:
        import torch as th

        tensor = self._tensor(obs)
        with th.no_grad():
            logits = self.policy.action_net(self.policy.mlp_extractor.forward_actor(
                self.policy.extract_features(tensor, self.policy.pi_features_extractor)))
        z = logits[0].double().numpy() / self.temperature
        return float(1.0 / (1.0 + np.exp(z[0] - z[1])))


def learned(model, meta: dict[str, Any], name: str) -> LearnedPolicy:
    """The trigger policy that runs ``model`` as in training (scales) and as its algorithm is tested.

    PPO and DQN act greedily; A2C samples softmax(logits / T) with the ``eval_temperature`` stored
    in the policy file (0.5, as the reference's A2C test), reseeded with every episode's seed.
    """
    actor = NetworkActor(model, scales_of(meta), normalisation_of(meta)[1], meta.get("eval_temperature"))
    return LearnedPolicy(actor.act, name=name, reseed=actor.reseed)


def load_policy(path: Path) -> LearnedPolicy:
    """A trained policy file as a :class:`LearnedPolicy`; :class:`InputError` naming the file otherwise."""
    model, meta = load_model(path)
    path = Path(path)
    label = path.parent.name if path.stem in ("policy", "final") and path.parent.name else path.stem
    try:
        return learned(model, meta, f"{meta['algo']}:{label}")
    except InputError as exc:
        raise InputError(str(path), str(exc)) from None
