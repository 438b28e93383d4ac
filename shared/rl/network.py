"""The decision layers of a trained network in numpy, with a bound on torch's rounding.

The trigger networks are small MLPs (6 -> 128 -> 2). Run through torch, one decision costs about
70 us, nearly all of it dispatch overhead; the same layers as float64 numpy cost a few us. The
float64 outputs z differ from torch's float32 ones by rounding only, and :meth:`DenseNet.forward`
returns a bound on that difference with them, so a caller can tell the decisions that float32
could take the other way (a near tie) and leave those to torch.

The bound: a float32 dot product of length n is within gamma_n |w|.|x| of the exact one
(gamma_n ~ n u, unit roundoff u = 2^-24); carried through the layers with the magnitudes
m' = |W| m + |b| (ReLU and tanh do not enlarge an error), the output error is at most
u (1 + sum over layers of (fan-in + 1)) m. We return four times that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UNIT_ROUNDOFF_F32 = 2.0 ** -24
SAFETY = 4.0
ACTIVATIONS = {"ReLU": lambda v: np.maximum(v, 0.0), "Tanh": np.tanh}


@dataclass(frozen=True)
class Dense:
    """One layer y = f(W x + b): weight (out, in), bias (out,), f a name of :data:`ACTIVATIONS` or None."""

    weight: np.ndarray
    bias: np.ndarray
    activation: str | None = None


class DenseNet:
    """A stack of :class:`Dense` layers evaluated in float64."""

    def __init__(self, layers: list[Dense]) -> None:
        if not layers:
            raise ValueError("a network needs at least one layer")
        self.layers = []
        for d in layers:
            w, b = np.asarray(d.weight, dtype=np.float64), np.asarray(d.bias, dtype=np.float64)
            self.layers.append((w, b, np.abs(w), np.abs(b), ACTIVATIONS[d.activation] if d.activation else None))
        fan_ins = sum(w.shape[1] + 1 for w, *_ in self.layers)
        self.rounding = SAFETY * UNIT_ROUNDOFF_F32 * (1 + fan_ins)

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outputs z (k,) for input x (n,), and a bound (k,) on |z - z_float32|."""
        v = np.asarray(x, dtype=np.float64)
        m = np.abs(v)
        for w, b, w_abs, b_abs, f in self.layers:
            v = w @ v + b
            m = w_abs @ m + b_abs
            if f is not None:
                v = f(v)
        return v, self.rounding * m


def dense_net(*modules) -> DenseNet | None:
    """The numpy twin of torch modules applied in order (``Sequential`` of ``Linear``, ``ReLU``,
    ``Tanh``, ``Flatten``, ``Identity``); None when any module is something else."""
    layers: list[Dense] = []
    for module in modules:
        children = list(module.children()) or [module]
        for child in children:
            kind = type(child).__name__
            if kind == "Linear":
                bias = child.bias.detach().numpy() if child.bias is not None else np.zeros(child.out_features)
                layers.append(Dense(child.weight.detach().numpy().copy(), bias.copy()))
            elif kind in ACTIVATIONS and layers and layers[-1].activation is None:
                layers[-1] = Dense(layers[-1].weight, layers[-1].bias, kind)
            elif kind not in ("Flatten", "Identity"):
                return None
    return DenseNet(layers) if layers else None
