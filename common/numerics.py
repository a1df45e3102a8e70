"""Small numeric helpers for the per-tick paths of a 1 kHz loop."""

from __future__ import annotations

import numpy as np


def clip(x: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
    """np.clip(x, lo, hi) as the two ufuncs it amounts to: np.clip's Python wrapper costs a few µs a call,
    much of a 1 kHz tick's budget when a tick clips several times. Same values, NaN handling and dtype as
    np.clip, except the sign of zero: a -0.0 clipped to a bound of 0.0 comes out as 0.0, not -0.0."""
    return np.minimum(np.maximum(x, lo), hi)
