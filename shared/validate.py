"""Small input checks shared by the core modules; each raises :class:`InputError` naming the field."""

from __future__ import annotations

import numpy as np
from pydantic import ValidationError

from shared.errors import InputError


def finite_array(value: object, field: str, shape: tuple[int | None, ...] | None = None) -> np.ndarray:
    """Return ``value`` as a float64 array after checking its shape and that it is finite.

    Args:
        value: anything ``np.asarray`` accepts.
        field: name used in the error message.
        shape: expected shape; ``None`` entries match any length.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(field, f"not a numeric array ({exc})") from None
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape, strict=True))
        if not ok:
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise InputError(field, f"expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise InputError(field, f"non-finite value at index {tuple(int(i) for i in bad)}")
    return arr


def first_problem(exc: ValidationError) -> InputError:
    """The first problem of a pydantic validation error as one :class:`InputError` (field: the
    dotted location, or the model's name; a validator's own message without pydantic's "Value error, ")."""
    first = exc.errors()[0]
    field = ".".join(str(part) for part in first["loc"]) or exc.title
    message = first["msg"].removeprefix("Value error, ")
    # a model's own check (no location) names its fields itself; its input is the whole model
    return InputError(field, f"{message} (got {first.get('input')!r})" if first["loc"] else message)
