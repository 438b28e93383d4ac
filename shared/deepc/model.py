"""SVD-reduced Hankel data model (paper eqs. 2, 4-6).

The stacked Hankel H = [H_L(u); H_L(y)] of the data is factorised H = W Sigma V^T and truncated
to rank r: H_bar = H V_1 = W_1 Sigma_1, so every trajectory the model admits is H_bar g_bar with
g_bar in R^r. The SVD is taken on the physical data (steps, mm), so r means what it means in the
paper. The blocks are then row-scaled (u / u_scale, y / y_scale) with the weights rescaled to
match: an exact reformulation, for any r, that brings every QP row to order one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.deepc.config import DeePCConfig
from shared.deepc.hankel import block_hankel, numerical_rank
from shared.errors import InputError
from shared.validate import finite_array


@dataclass(frozen=True)
class HankelModel:
    """Reduced, row-scaled data matrices; ``H_bar g`` = [u_ini; u; y_ini; y] in scaled units.

    Attributes:
        up: (m T_ini, r) past-input block U_p.
        uf: (m N, r) future-input block U_f.
        yp: (p T_ini, r) past-output block Y_p.
        yf: (p N, r) future-output block Y_f.
        singular_values: all singular values of the unscaled stacked Hankel, descending.
        rank: its numerical rank.
        config: the controller tuning it was built for.
    """

    up: np.ndarray
    uf: np.ndarray
    yp: np.ndarray
    yf: np.ndarray
    singular_values: np.ndarray
    rank: int
    config: DeePCConfig

    @property
    def r(self) -> int:
        """Number of kept singular directions (the dimension of g_bar)."""
        return self.up.shape[1]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.up.shape[0] // self.config.t_ini

    @property
    def p(self) -> int:
        """Number of outputs."""
        return self.yp.shape[0] // self.config.t_ini


def choose_rank(singular_values: np.ndarray, rank: int, config: DeePCConfig, n_past_inputs: int) -> int:
    """The truncation r the configuration asks for, never above the numerical ``rank``.

    r must exceed ``n_past_inputs`` = m T_ini, the number of hard equalities U_p g = u_ini of
    eq. (7): at r <= m T_ini they fix g_bar and leave the plan no freedom.
    """
    if config.energy_fraction is not None:
        energy = np.cumsum(singular_values**2) / np.sum(singular_values**2)
        r, field = min(int(np.searchsorted(energy, config.energy_fraction) + 1), rank), "energy_fraction"
    elif config.rank == "full":
        r, field = rank, "rank"
    elif config.rank > rank:
        raise InputError(
            "rank", f"r = {config.rank} exceeds the numerical rank {rank} of the Hankel matrix; "
            f"columns beyond it are numerically zero (use r <= {rank} or 'full')"
        )
    else:
        r, field = config.rank, "rank"
    if r <= n_past_inputs:
        asked = f"energy fraction {config.energy_fraction:g} keeps r = {r}" if field == "energy_fraction" \
            else f"r = {r}"
        raise InputError(field, f"{asked}, but r must exceed the {n_past_inputs} past-input equalities "
                                f"(m T_ini) or the plan has no freedom (numerical rank: {rank})")
    return r


def build_model(u_data: np.ndarray, y_data: np.ndarray, config: DeePCConfig) -> HankelModel:
    """Hankel matrices, SVD and truncation for input data (T, m) in steps and outputs (T, p) in mm.

    Raises :class:`InputError` naming ``u_data`` when the inputs do not excite every past-input
    direction (the equalities U_p g = u_ini of eq. (7) would have no solution for most u_ini).
    """
    u_data, y_data = finite_array(u_data, "u_data"), finite_array(y_data, "y_data")
    if u_data.ndim != 2 or y_data.ndim != 2 or len(u_data) != len(y_data):
        raise InputError("u_data/y_data", f"expected (T, m) and (T, p) of equal T, got {u_data.shape}, {y_data.shape}")
    depth = config.depth
    if len(u_data) < depth + 1:
        raise InputError("u_data", f"{len(u_data)} samples are too few for Hankel depth {depth}")
    m, p = u_data.shape[1], y_data.shape[1]
    h_u = block_hankel(u_data, depth)
    past = h_u[: m * config.t_ini]
    past_rank = numerical_rank(np.linalg.svd(past, compute_uv=False), past.shape)
    if past_rank < m * config.t_ini:
        raise InputError("u_data", f"the inputs excite {past_rank} of the {m * config.t_ini} past-input directions "
                                   f"(m T_ini): not persistently exciting, so u_ini cannot be matched")
    h_y = block_hankel(y_data, depth)
    stacked = np.vstack((h_u, h_y))
    w, sv, _ = np.linalg.svd(stacked, full_matrices=False)
    rank = numerical_rank(sv, stacked.shape)
    r = choose_rank(sv, rank, config, m * config.t_ini)
    reduced = w[:, :r] * sv[:r]  # H V_1 = W_1 Sigma_1
    split_u = m * config.t_ini
    n_u = m * depth
    split_y = n_u + p * config.t_ini
    return HankelModel(
        up=reduced[:split_u] / config.u_scale_steps,
        uf=reduced[split_u:n_u] / config.u_scale_steps,
        yp=reduced[n_u:split_y] / config.y_scale_mm,
        yf=reduced[split_y:] / config.y_scale_mm,
        singular_values=sv,
        rank=rank,
        config=config,
    )
