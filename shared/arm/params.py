"""Physical constants of the 3-tendon continuum module and its stepper actuators.

All lengths in mm, forces in N. The paper's model (Qi et al., T-Mech 2024) is stated in cm:
K_b = 20.02 N cm^2 = 2002 N mm^2 and K_c = 3.10 N/cm^2 = 0.031 N/mm^2. The static equations are
unit-consistent, so the same solution results in either system (tested).
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator


class TendonModel(BaseModel):
    """Geometry and stiffness of one soft module (the reference implementation's constants)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    length_mm: float = Field(93.0, gt=0, description="backbone length L")
    tendon_offset_mm: float = Field(12.5, gt=0, description="radial tendon offset d")
    bending_stiffness_n_mm2: float = Field(2002.0, gt=0, description="bending stiffness K_b")
    contact_stiffness_n_per_mm2: float = Field(0.031, gt=0, description="cable-contact stiffness K_c")
    n_tendons: int = Field(3, ge=3, le=3, description="tendons at angles 2 pi i / n (the solver is written for 3)")
    fallback_max_curvature_per_mm: float = Field(
        0.05, gt=0, description="k_b clip of the linear fallback for lengths without a static solution (0.5/cm)"
    )

    @property
    def tendon_angles_rad(self) -> tuple[float, ...]:
        """Angular positions a_i of the tendons around the backbone."""
        return tuple(2.0 * math.pi * i / self.n_tendons for i in range(self.n_tendons))


class Actuator(BaseModel):
    """Stepper + pulley transmission that turns absolute step counts into tendon lengths."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    pulley_diameter_mm: float = Field(10.0, gt=0, description="pulley diameter")
    steps_per_rev: int = Field(3200, gt=0, description="micro-steps per pulley revolution")
    min_length_frac: float = Field(0.70, gt=0, description="shortest tendon length, fraction of L")
    max_length_frac: float = Field(1.15, gt=0, description="longest tendon length, fraction of L")
    max_abs_steps: int = Field(
        3200, gt=0, description="actuator range: |steps| beyond this is rejected (one pulley revolution)"
    )

    @property
    def mm_per_step(self) -> float:
        """Tendon travel per step (10 pi / 3200 = 0.0098175 mm by default)."""
        return math.pi * self.pulley_diameter_mm / self.steps_per_rev

    @model_validator(mode="after")
    def _check_range(self) -> Actuator:
        if self.min_length_frac >= self.max_length_frac:
            raise ValueError("min_length_frac must be below max_length_frac")
        return self


class ArmParams(BaseModel):
    """Everything the ideal twin needs: module, actuator and measurement noise."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    module: TendonModel = TendonModel()
    actuator: Actuator = Actuator()
    noise_std_mm: float = Field(0.02, ge=0, description="i.i.d. Gaussian tip-measurement noise per axis")
    max_bending_rad: float = Field(
        math.radians(60.0), gt=0, description="workspace limit on the bending angle theta"
    )
    workspace_tol_mm: float = Field(
        1.0, gt=0, description="largest distance of a reference point from the reachable tip surface"
    )
