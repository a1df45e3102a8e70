"""Small numeric helpers for the per-tick paths of a 1 kHz loop."""

from __future__ import annotations

import math

import numpy as np


def clip(x: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
    """np.clip(x, lo, hi) as the two ufuncs it amounts to: np.clip's Python wrapper costs a few µs a call,
    much of a 1 kHz tick's budget when a tick clips several times. Same values, NaN handling and dtype as
    np.clip, except the sign of zero: a -0.0 clipped to a bound of 0.0 comes out as 0.0, not -0.0."""
    return np.minimum(np.maximum(x, lo), hi)


def vector_norm(v: np.ndarray) -> float:
    """‖v‖ of a short vector in Python floats (math.hypot). Timed call by call (thread_time_ns) inside the
    slave's step, with all three stations stepped offline at 1 kHz, `ndarray.dot` (hence np.linalg.norm)
    of a 3-vector cost ~30 µs on average against ~2 µs for this (np.matmul ~6 µs), though ~1 µs in a
    micro-benchmark. Equal to np.linalg.norm within an ulp or two (hypot is the more accurate of the two);
    unlike sqrt(v·v), hypot(inf, nan) is inf (callers pass finite vectors)."""
    return math.hypot(*np.asarray(v, dtype=np.float64).tolist())
