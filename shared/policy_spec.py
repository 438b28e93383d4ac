"""Turn a policy specification string into a trigger policy.

``periodic`` | ``threshold:<mm>`` | a path to a trained policy file (see :mod:`shared.rl.policy_io`).
"""

from __future__ import annotations

from pathlib import Path

from shared.errors import InputError
from shared.trigger.policies import PeriodicPolicy, ThresholdPolicy, TriggerPolicy


def parse_policy(spec: str) -> TriggerPolicy:
    """Build the policy named by ``spec``; raises :class:`InputError` naming ``policy`` otherwise."""
    if spec == "periodic":
        return PeriodicPolicy()
    if spec.startswith("threshold:"):
        text = spec.split(":", 1)[1]
        try:
            value = float(text)
        except ValueError:
            raise InputError("policy", f"threshold {text!r} is not a number (use threshold:<mm>)") from None
        return _named(ThresholdPolicy, value)
    path = Path(spec)
    try:
        exists = path.is_file()
    except (OSError, ValueError) as exc:  # a name the OS refuses to look up (too long)
        raise InputError("policy", f"{_shown(spec)} is no file name this system accepts ({exc.strerror or exc})") \
            from None
    if not exists:
        raise InputError("policy", f"{_shown(spec)} is neither periodic, threshold:<mm> nor an existing policy file")
    from shared.rl.policy_io import load_policy  # torch is imported only when a learned policy is used

    return _named(load_policy, path)


def _shown(spec: str, limit: int = 80) -> str:
    """``spec`` quoted for a message, its middle cut out when it is long."""
    if len(spec) <= limit:
        return repr(spec)
    return f"{spec[:limit // 2]!r}...{spec[-limit // 2:]!r} ({len(spec)} characters)"


def _named(build, argument) -> TriggerPolicy:
    """``build(argument)``, its input error restated as one of ``policy`` (keeping its own field in the text)."""
    try:
        return build(argument)
    except InputError as exc:
        raise InputError("policy", str(exc)) from None
