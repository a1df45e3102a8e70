"""Slave-side control maths: restoration, arbitration (Eq. 13), Cartesian PID and limits. Pure code.

States are arrays of shape (3, 3): one row per Cartesian axis, columns [x m, ẋ m/s, ẍ m/s²].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

# ---------------------------------------------------------------- restoration: X_d → X_mf


class Restoration(Protocol):
    """Restores the delayed master command X_d into X_mf (paper §II-B)."""

    name: str

    def restore(self, X_d: np.ndarray, age_s: float) -> np.ndarray:
        """X_d (3, 3) as received; `age_s` = consume time − the sender's send_ns (a measurement)."""
        ...


class NoRestoration:
    """Use the delayed command as it is: X_mf = X_d."""

    name = "none"

    def restore(self, X_d: np.ndarray, age_s: float) -> np.ndarray:
        return X_d.copy()


class LinearExtrapolation:
    """X_mf = x_d + ẋ_d·age, from the received state and the measured message age (no delay knowledge)."""

    name = "linear_extrapolation"

    def restore(self, X_d: np.ndarray, age_s: float) -> np.ndarray:
        return extrapolate(X_d, age_s, order=1)


def extrapolate(X: np.ndarray, age_s: float | np.ndarray, order: int) -> np.ndarray:
    """Constant-velocity (order 1) or constant-acceleration (order 2) prediction of a (…, 3, 3) state."""
    X = np.asarray(X, dtype=np.float64)
    age = np.asarray(age_s, dtype=np.float64)[..., None]
    x, v, a = X[..., 0], X[..., 1], X[..., 2]
    out = X.copy()
    if order == 1:
        out[..., 0] = x + v * age
    elif order == 2:
        out[..., 0] = x + v * age + 0.5 * a * age**2
        out[..., 1] = v + a * age
    else:
        raise ValueError(f"order must be 1 or 2, got {order}")
    return out


# ---------------------------------------------------------------- arbitration: W_m


@dataclass
class ArbitrationInput:
    """What an arbitration strategy may look at on one tick."""

    X_mf: np.ndarray  # restored master state (3, 3)
    X_cpf: np.ndarray  # co-pilot filtered state (3, 3)
    x_ref_m: np.ndarray | None  # task target (3,), when the task is known
    dt_s: float


class Arbitration(Protocol):
    name: str

    def weights(self, inp: ArbitrationInput) -> np.ndarray:
        """Diagonal of W_m (3,): the co-pilot's weight per axis, within [0, 1]."""
        ...


class FixedArbitration:
    """A constant co-pilot weight on every axis (the classic fixed authority factor)."""

    def __init__(self, copilot_weight: float, name: str = "fixed") -> None:
        if not 0.0 <= copilot_weight <= 1.0:
            raise ValueError(f"copilot_weight must lie in [0, 1], got {copilot_weight}")
        self.copilot_weight = copilot_weight
        self.name = name

    def weights(self, inp: ArbitrationInput) -> np.ndarray:
        return np.full(3, self.copilot_weight)


def blend(W_m: np.ndarray, X_cpf: np.ndarray, X_mf: np.ndarray) -> np.ndarray:
    """Eq. 13: X_sc = W_m X_cpf + (I − W_m) X_mf, applied to position, velocity and acceleration.

    W_m is diagonal, given as its diagonal (3,); each row of the states is one axis.
    """
    w = np.asarray(W_m, dtype=np.float64)[:, None]
    return w * X_cpf + (1.0 - w) * X_mf  # Eq. 13


class RateLimiter:
    """Moves an applied value toward a target at most `max_rate_per_s` per second."""

    def __init__(self, initial: np.ndarray | float, max_rate_per_s: float) -> None:
        self.value = np.array(initial, dtype=np.float64)
        self.max_rate_per_s = max_rate_per_s

    def step(self, target: np.ndarray, dt_s: float) -> np.ndarray:
        max_step = self.max_rate_per_s * dt_s
        self.value = self.value + np.clip(np.asarray(target) - self.value, -max_step, max_step)
        return self.value.copy()


# ---------------------------------------------------------------- PID and limits


@dataclass(frozen=True)
class PidGains:
    """Cartesian PID on the end-effector position error (the paper's state-feedback controller)."""

    kp_per_s: float = 40.0  # proportional: error fraction removed per second
    ki_per_s2: float = 20.0  # integral
    kd: float = 0.0  # derivative (dimensionless, on the error rate)
    integral_limit_m_s: float = 0.05  # anti-windup bound on ki·∫e


class CartesianPid:
    """v_cmd = ẋ_sc + Kp e + Ki ∫e dt + Kd ė, with e = x_sc − x_ee (per axis)."""

    def __init__(self, gains: PidGains = PidGains()) -> None:
        self.gains = gains
        self.reset()

    def reset(self) -> None:
        self._integral = np.zeros(3)
        self._prev_error: np.ndarray | None = None

    def step(self, x_sc: np.ndarray, v_sc: np.ndarray, x_ee: np.ndarray, dt_s: float) -> np.ndarray:
        g = self.gains
        e = np.asarray(x_sc) - np.asarray(x_ee)
        self._integral = np.clip(
            self._integral + g.ki_per_s2 * e * dt_s, -g.integral_limit_m_s, g.integral_limit_m_s
        )
        de = np.zeros(3) if self._prev_error is None else (e - self._prev_error) / dt_s
        self._prev_error = e
        return np.asarray(v_sc) + g.kp_per_s * e + self._integral + g.kd * de


def limit_step(x_now_m: np.ndarray, x_target_m: np.ndarray, max_speed_m_s: float, dt_s: float) -> np.ndarray:
    """Shorten the move x_now → x_target so the end effector moves at most max_speed·dt this tick."""
    d = np.asarray(x_target_m) - np.asarray(x_now_m)
    n = float(np.linalg.norm(d))
    cap = max_speed_m_s * dt_s
    return np.asarray(x_target_m) if n <= cap else np.asarray(x_now_m) + d * (cap / n)


def clip_to_box(x_m: np.ndarray, lo_m, hi_m) -> np.ndarray:
    """Keep a Cartesian target inside the workspace box."""
    return np.clip(x_m, lo_m, hi_m)
