"""Shared argument checks: every message names the argument and what is wrong."""

from __future__ import annotations

import numpy as np


def as_float_array(arg: str, value, ndim: int | None = None, shape: tuple | None = None) -> np.ndarray:
    """Converts ``value`` to a float64 array, checking rank, shape (None = any size) and finiteness."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{arg}: expected an array of numbers, got {type(value).__name__} ({exc})") from None
    if ndim is not None and a.ndim != ndim:
        want = shape if shape is not None else f"{ndim}-D"
        raise ValueError(f"{arg}: expected {_fmt(want)}, got {_fmt(a.shape)}")
    if shape is not None:
        for want, got in zip(shape, a.shape):
            if want is not None and want != got:
                raise ValueError(f"{arg}: expected {_fmt(shape)}, got {_fmt(a.shape)}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ValueError(f"{arg}: contains a non-finite value ({a[tuple(bad)]}) at index {tuple(int(i) for i in bad)}")
    return a


def _fmt(shape) -> str:
    if isinstance(shape, str):
        return shape
    parts = ["M" if s is None else str(s) for s in shape]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"
