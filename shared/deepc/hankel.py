"""Block Hankel matrices (paper eq. 2) and the persistency-of-excitation check."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.errors import InputError


def block_hankel(signal: np.ndarray, depth: int) -> np.ndarray:
    """Block Hankel matrix of depth L of a signal.

    Args:
        signal: (T, m) samples.
        depth: number of block rows L, 1 <= L <= T.

    Returns:
        (m L, T - L + 1) matrix whose column j stacks samples j .. j + L - 1.
    """
    if signal.ndim != 2:
        raise InputError("signal", f"expected shape (T, m), got {signal.shape}")
    samples, width = signal.shape
    if not 1 <= depth <= samples:
        raise InputError("depth", f"must lie in [1, {samples}], got {depth}")
    columns = samples - depth + 1
    windows = np.lib.stride_tricks.sliding_window_view(signal, (depth, width))[:columns, 0]
    return windows.reshape(columns, depth * width).T.copy()


@dataclass(frozen=True)
class ExcitationReport:
    """Persistency of excitation of an input sequence of order ``depth`` (Willems' lemma).

    Attributes:
        depth: Hankel depth checked (L + n).
        rank: numerical rank of the input Hankel of that depth.
        full_rank: m * depth, the rank persistent excitation requires.
        singular_values: of that Hankel, descending.
    """

    depth: int
    rank: int
    full_rank: int
    singular_values: np.ndarray

    @property
    def persistently_exciting(self) -> bool:
        """True when the input Hankel has full row rank."""
        return self.rank == self.full_rank


def numerical_rank(singular_values: np.ndarray, shape: tuple[int, int]) -> int:
    """Rank with NumPy's default tolerance sigma_max * max(shape) * eps."""
    if singular_values.size == 0:
        return 0
    tol = singular_values[0] * max(shape) * np.finfo(float).eps
    return int(np.sum(singular_values > tol))


def excitation_report(u: np.ndarray, depth: int) -> ExcitationReport:
    """Check that inputs ``u`` (T, m) are persistently exciting of order ``depth``."""
    hankel = block_hankel(u, depth)
    sv = np.linalg.svd(hankel, compute_uv=False)
    return ExcitationReport(depth, numerical_rank(sv, hankel.shape), hankel.shape[0], sv)
