"""Settings of the trigger MDP (paper §III-C, and the reference implementation's settings): reward, references, domains.

Every model is frozen and rejects unknown fields, so a typo in a config file names the field.
"""

from __future__ import annotations

from typing import Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.errors import InputError
from shared.limits import MAX_ENV_EPISODE_STEPS, MAX_RHO
from shared.metrics import REWARD_WEIGHT
from shared.references import EPISODE_STEPS
from shared.validate import first_problem

Range = tuple[float, float]
M = TypeVar("M", bound=BaseModel)
ALGOS = ("dqn", "a2c", "ppo")
Algo = Literal["dqn", "a2c", "ppo"]


def check_algo(algo: str) -> str:
    """``algo`` if it is one of dqn, a2c, ppo; else a one-line :class:`InputError` naming it."""
    if algo not in ALGOS:
        raise InputError("algo", f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}")
    return algo


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class CurriculumConfig(_Frozen):
    """Random training references: circles and multi-step holds in (bending angle, direction)."""

    circle_fraction: float = Field(0.5, ge=0, le=1, description="share of episodes on a random circle")
    theta_deg: Range = Field((20.0, 55.0), description="bending angle range of circles and holds (deg)")
    period_steps: tuple[int, int] = Field((96, 192), description="circle period range (samples)")
    hold_steps: tuple[int, int] = Field((20, 60), description="length range of one hold (samples)")

    @model_validator(mode="after")
    def _ordered(self) -> CurriculumConfig:
        for name in ("theta_deg", "period_steps", "hold_steps"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be an increasing positive range, got ({lo}, {hi})")
        if self.theta_deg[1] > 60.0:
            raise ValueError("theta_deg must stay within the 60 deg workspace")
        return self


class ReferenceConfig(_Frozen):
    """Which reference an episode tracks."""

    kind: Literal["circle", "multistep", "curriculum"] = Field(
        "circle", description="the paper's circle (Table I), the unseen multi-step, or random curricula")
    curriculum: CurriculumConfig = CurriculumConfig()


class RandomisationConfig(_Frozen):
    """Domain randomisation over the twin's non-ideal effects (shared.arm.effects).

    At each reset every effect is switched on with ``effect_probability`` and, when on, drawn
    uniformly from its range; the payload offset gets a uniform random direction in the x-y plane.
    """

    enabled: bool = Field(False, description="randomise the twin at every reset")
    effect_probability: float = Field(0.5, ge=0, le=1, description="chance each effect is on in an episode")
    lag_time_constant_s: Range = Field((0.02, 0.15), description="first-order stepper lag (s)")
    max_rate_steps_per_s: Range = Field((1200.0, 4000.0), description="stepper slew limit (steps/s)")
    backlash_steps: Range = Field((2.0, 20.0), description="tendon play (steps)")
    latency_samples: tuple[int, int] = Field(
        (0, 0), description="measurement delay (samples); off by default: one sample already breaks DeePC")
    dropout_prob: Range = Field((0.01, 0.05), description="chance a measurement is lost")
    payload_offset_mm: Range = Field((0.1, 1.0), description="magnitude of a constant tip offset (mm)")

    @model_validator(mode="after")
    def _ordered(self) -> RandomisationConfig:
        for name in ("lag_time_constant_s", "max_rate_steps_per_s", "backlash_steps", "latency_samples",
                     "dropout_prob", "payload_offset_mm"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be a range 0 <= low <= high, got ({lo}, {hi})")
        if self.dropout_prob[1] >= 1:
            raise ValueError("dropout_prob must stay below 1")
        if self.latency_samples[1] > 20:
            raise ValueError("latency_samples must stay <= 20")
        return self


class NormalisationConfig(_Frozen):
    """Optional scaling that makes rho mean the same in every domain (off for Table I).

    When enabled, a periodic-DeePC calibration episode on the calibration circle (not the test circle) measures, in the
    episode's domain, the RMS tracking error sigma_e and error change sigma_de (mm, pooled over
    axes) and the mean stage cost c = mean ||e||^2_W over the last 144 steps. The observation
    becomes clip([e / sigma_e, de / sigma_de], +-clip) and the reward
    -(||e||^2_W / c + rho delta_t): rho is the price of one solve in units of the periodic
    controller's own tracking cost per step.
    """

    enabled: bool = Field(False, description="scale observations and the tracking term of the reward")
    calibration: Literal["per_domain", "nominal"] = Field(
        "per_domain", description="calibrate every randomised domain, or once on the nominal twin")
    clip: float = Field(10.0, gt=0, description="bound of the scaled observation")


class EnvConfig(_Frozen):
    """The MDP of ``SoftArmTrigger-v0``."""

    rho: float = Field(0.5, gt=0, le=MAX_RHO, description="price of one solve in the reward")
    weight: float = Field(REWARD_WEIGHT, gt=0, description="W = weight * I of the tracking term (1/mm^2)")
    episode_steps: int = Field(EPISODE_STEPS, ge=2, le=MAX_ENV_EPISODE_STEPS,
                               description="steps per episode (truncation)")
    reference: ReferenceConfig = ReferenceConfig()
    randomisation: RandomisationConfig = RandomisationConfig()
    normalisation: NormalisationConfig = NormalisationConfig()


def validated(model: type[M], data: object) -> M:
    """``model.model_validate(data)``, with the first problem raised as a one-line :class:`InputError`."""
    if isinstance(data, model):
        return data
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise first_problem(exc) from None
