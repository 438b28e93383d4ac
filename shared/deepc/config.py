"""Tuning of the DeePC controller (paper §IV-A, and the reference implementation's settings)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from shared.errors import InputError

Rank = int | Literal["full"]


def checked_rank(value: int | str) -> Rank:
    """``value`` as an SVD truncation: an integer r >= 1 (also as text) or 'full'; ValueError otherwise."""
    if value == "full":
        return "full"
    if isinstance(value, str):
        try:
            value = int(value)
        except ValueError:
            raise ValueError(f"{value!r} is neither an integer nor 'full'") from None
    if value < 1:
        raise ValueError(f"must be an integer >= 1 or 'full', got {value}")
    return value


class DeePCConfig(BaseModel):
    """Horizons, weights, constraints and the SVD truncation of the regularised SVD-DeePC QP."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    t_ini: int = Field(20, ge=1, description="past window T_ini (samples)")
    horizon: int = Field(25, ge=2, description="prediction horizon N (samples)")
    q_weight: float = Field(800.0, gt=0, description="output tracking weight Q = q I (1/mm^2)")
    r_weight: float = Field(1e-5, ge=0, description="input weight R = r I on absolute steps (1/step^2)")
    lambda_g: float = Field(300.0, gt=0, description="regulariser on the reduced decision vector")
    lambda_y: float = Field(1500.0, gt=0, description="weight of the past-output slack sigma_y (1/mm^2)")
    u_min_steps: float = Field(-1200.0, description="lower input bound, every channel")
    u_max_steps: float = Field(1200.0, description="upper input bound, every channel")
    y_min_mm: tuple[float, float, float] = Field((-100.0, -100.0, -100.0), description="output lower bounds")
    y_max_mm: tuple[float, float, float] = Field((100.0, 100.0, 0.0), description="output upper bounds")
    rank: Rank = Field(
        "full", description="SVD truncation r; 'full' keeps the numerical rank of the Hankel matrix"
    )
    energy_fraction: float | None = Field(
        None, gt=0, le=1, description="if set, the smallest r whose singular values hold this energy share"
    )
    u_scale_steps: float = Field(1200.0, gt=0, description="input scale of the QP rows (exact rescaling)")
    y_scale_mm: float = Field(100.0, gt=0, description="output scale of the QP rows (exact rescaling)")

    @property
    def depth(self) -> int:
        """Hankel depth L = T_ini + N."""
        return self.t_ini + self.horizon

    def check_actuator_range(self, max_abs_steps: float) -> None:
        """Refuse input bounds that reach beyond +-``max_abs_steps``, the commands the plant accepts
        (:class:`InputError` naming the bound): a plan out there would end the episode at its first step."""
        for field, bound in (("u_min_steps", self.u_min_steps), ("u_max_steps", self.u_max_steps)):
            if abs(bound) > max_abs_steps:
                raise InputError(field, f"{bound:g} is beyond the actuator range +-{max_abs_steps:g} steps")

    _rank = field_validator("rank")(checked_rank)

    @model_validator(mode="after")
    def _check(self) -> DeePCConfig:
        if self.u_min_steps >= self.u_max_steps:
            raise ValueError("u_min_steps must be below u_max_steps")
        if any(lo >= hi for lo, hi in zip(self.y_min_mm, self.y_max_mm, strict=True)):
            raise ValueError("every y_min_mm must be below its y_max_mm")
        if self.rank != "full" and self.energy_fraction is not None:
            raise ValueError("give either rank or energy_fraction, not both")
        return self
