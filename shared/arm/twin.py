"""The digital twin of the arm: static tendon model, actuator mapping, noise and optional effects.

It implements :class:`shared.arm.plant.Plant`, the interface the real arm's serial bridge shares.
"""

from __future__ import annotations

import collections

import numpy as np

from shared.arm.effects import ActuatorDynamics, MeasurementChannel, NonIdealEffects
from shared.arm.fk import FKBranch, FKSolution, ForwardKinematics
from shared.arm.kinematics import check_steps, lengths_from_steps, tip_from_pose
from shared.arm.params import ArmParams
from shared.arm.plant import TipMeasurement


class SimArm:
    """Simulated arm. ``step(steps)`` applies an absolute motor command and returns the next tip.

    Args:
        params: module, actuator and noise constants.
        effects: opt-in non-ideal effects (all off by default).
        seed: seed of the measurement noise and of the dropout (two independent streams).
    """

    def __init__(self, params: ArmParams | None = None, effects: NonIdealEffects | None = None,
                 seed: int | None = 0) -> None:
        self.params = params or ArmParams()
        self.effects = effects or NonIdealEffects()
        self.fk = ForwardKinematics(self.params.module)
        self.branch_counts: collections.Counter[FKBranch] = collections.Counter()
        self._seed(seed)
        self.reset()

    def _seed(self, seed: int | None) -> None:
        # Noise and dropout draw from separate streams, so switching dropout on leaves the noise
        # as it was (the noise stream is default_rng(seed)'s, with or without dropout).
        sequence = np.random.SeedSequence(seed)
        self.rng = np.random.default_rng(sequence)
        self._dropout_rng = np.random.default_rng(sequence.spawn(1)[0])

    def reset(self, seed: int | None = None) -> TipMeasurement:
        """Return to the straight pose with zero steps; the first measurement is noise-free, payload offset
        included. A ``seed`` restarts the noise and dropout streams; None continues them."""
        if seed is not None:
            self._seed(seed)
        self._dynamics = ActuatorDynamics(self.effects)
        self._channel = MeasurementChannel(self.effects, self._dropout_rng)
        self._warm: FKSolution | None = None
        self.branch_counts.clear()
        start = np.array([0.0, 0.0, -self.params.module.length_mm]) + np.asarray(self.effects.payload_offset_mm)
        self._channel.reset(start)
        return TipMeasurement(start, fresh=True, fk_branch=None)

    def true_tip(self, steps: np.ndarray) -> tuple[np.ndarray, FKSolution]:
        """Noise-free tip (mm) for effective tendon steps (3,), warm-starting FK; no effects applied."""
        lengths = lengths_from_steps(steps, self.params.module, self.params.actuator)
        solution = self.fk.solve(lengths, warm=self._warm)
        if solution.branch.solved:
            self._warm = solution
        return np.array(tip_from_pose(solution.theta_rad, solution.direction_rad,
                                      self.params.module.length_mm)), solution

    def step(self, steps: np.ndarray) -> TipMeasurement:
        """Apply the absolute command ``steps`` (3,) and measure the tip (mm)."""
        command = check_steps(steps, self.params.actuator)
        effective = self._dynamics.apply(command) if self.effects.active else command
        tip, solution = self.true_tip(effective)
        self.branch_counts[solution.branch] += 1
        tip = tip + np.asarray(self.effects.payload_offset_mm)
        if self.params.noise_std_mm > 0.0:
            tip = tip + self.rng.normal(0.0, self.params.noise_std_mm, 3)
        delivered, fresh = self._channel.deliver(tip)
        return TipMeasurement(delivered, fresh=fresh, fk_branch=solution.branch)

    def close(self) -> None:
        """Nothing to release; present for the :class:`Plant` interface."""
