"""Slave-side control maths: restoration, arbitration (Eq. 13), Cartesian PID and limits. Pure code.

States are arrays of shape (3, 3): one row per Cartesian axis, columns [x m, ẋ m/s, ẍ m/s²].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from common.ddpg import (
    ActorParams,
    actor_forward_rows,
    arbitration_obs_rows,
    restoration_obs,
    restoration_obs_rows,
    weight_from_action,
)
from common.history import MAX_AGE_S, MAX_OPERATOR_SPEED_M_S, HistoryPredictor, SentHistory
from common.messages import MasterCommand
from common.numerics import clip

# ---------------------------------------------------------------- restoration: X_d → X_mf


class Restoration(Protocol):
    """Restores the delayed master command X_d into X_mf (paper §II-B)."""

    name: str

    def restore(self, X_d: np.ndarray, age_s: float) -> np.ndarray:
        """X_d (3, 3) as received; `age_s` = consume time − the sender's send_ns (a measurement)."""
        ...

    def observe(self, msg: MasterCommand) -> None:
        """Every accepted master command, in order; only history strategies keep anything."""
        ...


class _Memoryless:
    """Restorations that look at the latest received state only."""

    def observe(self, msg: MasterCommand) -> None:
        return None


class NoRestoration(_Memoryless):
    """Use the delayed command as it is: X_mf = X_d."""

    name = "none"

    def restore(self, X_d: np.ndarray, age_s: float) -> np.ndarray:
        return X_d.copy()


class LinearExtrapolation(_Memoryless):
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


class LearnedRestoration(_Memoryless):
    """DDPG1 (Eq. 7–11): x_mf = x_d + a per axis, a from the trained actor; `ddpg` sees (ẋ_d, ẍ_d), `ddpg_age`
    also the measured message age (common/ddpg.py). Numpy inference, weights shared across axes."""

    def __init__(self, actor: ActorParams, mode: str, model_path: str | None = None) -> None:
        restoration_obs(mode, np.zeros((1, 3)), 0.0)  # validates the mode
        self.actor = actor
        self.name = mode
        self.model_path = model_path

    def restore(self, X_d: np.ndarray, age_s: float) -> np.ndarray:
        X_mf = np.array(X_d, dtype=np.float64)
        rows = X_mf.tolist()
        a = actor_forward_rows(self.actor, restoration_obs_rows(self.name, rows, float(age_s)))
        X_mf[:, 0] += a  # X_mf = X_d + DDPG1 output (§II-B, the text before Eq. 7; unnumbered)
        return X_mf


class HistoryRestoration:
    """`history_lstsq`: x_mf = x_d + a, a from the received history by the least-squares predictor
    (common/history.py), over the horizon from the state's sample time to now (the measured age plus the
    sender's sample-to-publish time). The history is per master epoch; until it reaches back a full
    second (start, outage, restart), or while it moves faster than an operator can (a jump, a fault), the
    restoration is linear extrapolation over the same horizon, bounded like the predictor's correction.
    The horizon is clamped to [0, MAX_AGE_S] (a sender clock step must not extrapolate over hours)."""

    name = "history_lstsq"

    def __init__(self, predictor: HistoryPredictor, model_path: str | None = None) -> None:
        self.predictor = predictor
        self.model_path = model_path
        self.history = SentHistory()
        self._epoch: int | None = None
        self._publish_lag_s = 0.0  # send_ns − sample_ns of the newest command
        self.using_history = False  # the last restore used the predictor (not the fallback)

    def observe(self, msg: MasterCommand) -> None:
        if msg.epoch != self._epoch:  # a restarted master: its old history is another session's
            self.history.clear()
            self._epoch = msg.epoch
        sample_ns = msg.sample_ns or msg.send_ns
        self._publish_lag_s = (msg.send_ns - sample_ns) * 1e-9
        self.history.push(sample_ns * 1e-9, [axis[0] for axis in msg.state_m])

    def restore(self, X_d: np.ndarray, age_s: float) -> np.ndarray:
        horizon_s = min(max(float(age_s) + self._publish_lag_s, 0.0), MAX_AGE_S)
        X_mf = np.array(X_d, dtype=np.float64)
        rows = X_mf.tolist()
        lagged = self.history.lagged() if self.history.full else None
        self.using_history = lagged is not None and self.predictor.plausible(rows, lagged)
        if self.using_history:
            X_mf[:, 0] += self.predictor.correction_rows(rows, lagged, horizon_s)
        else:  # bounded linear extrapolation over the same horizon
            reach = MAX_OPERATOR_SPEED_M_S * horizon_s
            X_mf[:, 0] += np.clip(X_mf[:, 1] * horizon_s, -reach, reach)
        return X_mf


# ---------------------------------------------------------------- arbitration: W_m


@dataclass
class ArbitrationInput:
    """What an arbitration strategy may look at on one tick."""

    X_mf: np.ndarray  # restored master state (3, 3)
    X_cpf: np.ndarray  # co-pilot filtered state (3, 3)
    x_ref_m: np.ndarray | None  # task target (3,), when the task is known
    dt_s: float
    X_d: np.ndarray | None = None  # the master command as received (3, 3): the fusion x_mc at its sample
    operators_m: list[tuple[int, list[float]]] | None = None  # (k, z_k) of each engaged master operator
    master_sample_s: float = 0.0  # the master command's sample time (the sender's clock, s)
    copilot_sample_s: float = 0.0  # the co-pilot command's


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


class LearnedArbitration:
    """DDPG2: the actor's tanh output → absolute co-pilot weight in `weight_bounds` (Remark 3), applied from
    `initial_copilot_weight` through a rate limiter. Needs the task target (the paper's premise); the
    observation (`common.ddpg.arbitration_obs`) is one number per axis, φ = atanh(2·w_ls − 1), with w_ls the
    per-step least-squares weight against that target."""

    name = "ddpg"

    def __init__(
        self,
        actor: ActorParams,
        weight_bounds: tuple[float, float],
        initial_copilot_weight: float,
        max_weight_rate_per_s: float,
        model_path: str | None = None,
    ) -> None:
        weight_from_action(0.0, weight_bounds)  # validates the bounds
        self.actor = actor
        self.weight_bounds = weight_bounds
        self.limiter = RateLimiter(np.full(3, initial_copilot_weight), max_weight_rate_per_s)
        self.model_path = model_path

    def weights(self, inp: ArbitrationInput) -> np.ndarray:
        if inp.x_ref_m is None:
            raise ValueError("arbitration 'ddpg' needs the task target; use 'unknown_target' without one")
        x_ref = np.asarray(inp.x_ref_m, dtype=np.float64).tolist()  # floats, not slower numpy scalars
        obs = arbitration_obs_rows(inp.X_mf[:, 0].tolist(), inp.X_cpf[:, 0].tolist(), x_ref)
        lo, hi = self.weight_bounds  # weight_from_action in Python floats (the live path: 3 axes)
        half = 0.5 * (hi - lo)
        target = [
            lo + half * ((-1.0 if u < -1.0 else 1.0 if u > 1.0 else u) + 1.0)
            for u in actor_forward_rows(self.actor, obs)
        ]
        return self.limiter.step(target, inp.dt_s)


class UnknownTargetArbitration:
    """Arbitration that never reads X_ref: trust the smoother source (our extension, DESIGN.md §3).

    A human drawing a task moves smoothly; a subjective error is an extra excursion, which adds acceleration
    (a 6 cm excursion over 2.5 s peaks near 0.19 m/s², against 0.04 m/s² on a 0.1 m / 10 s circle). Per axis,
    each source's acceleration energy E_s = EMA_τ(ẍ_s²) (from its Kalman state, τ = `window_s`) sets the
    co-pilot weight w = E_m^p / (E_m^p + E_c^p): ½ when both are alike, toward the co-pilot when the master
    is the rougher, mapped into `weight_bounds` and applied through the rate limiter from
    `initial_copilot_weight`. `floor_m_s2` keeps the ratio defined when both are at rest; set between the
    task's own acceleration and an excursion's, it also keeps the weight near ½ until one source is clearly
    the rougher. Defaults (τ 0.15 s, p 8, floor 0.08 m/s²; were 0.25 s, 2, 0.02) chosen on replicate seeds
    101–106 of the dual- and triple-pilot scenarios, not the reported seeds 0–4: against `fixed_half` there
    0.94× (dual) and 0.79× (triple), against 1.00× and 0.88× before. Slow co-pilot errors (5 cm over 5 s)
    add too little acceleration to be seen, which bounds what this cue can do on the dual-pilot run.
    """

    name = "unknown_target"

    def __init__(
        self,
        weight_bounds: tuple[float, float],
        initial_copilot_weight: float,
        max_weight_rate_per_s: float,
        window_s: float = 0.15,
        power: float = 8.0,
        floor_m_s2: float = 0.08,
    ) -> None:
        weight_from_action(0.0, weight_bounds)
        if window_s <= 0 or power <= 0 or floor_m_s2 <= 0:
            raise ValueError("window_s, power and floor_m_s2 must be positive")
        self.weight_bounds = weight_bounds
        self.window_s = window_s
        self.power = power
        self.floor_m_s2 = floor_m_s2
        self.limiter = RateLimiter(np.full(3, initial_copilot_weight), max_weight_rate_per_s)
        self._E: np.ndarray | None = None  # (2, 3): master, co-pilot

    def weights(self, inp: ArbitrationInput) -> np.ndarray:
        acc2 = np.stack([inp.X_mf[:, 2], inp.X_cpf[:, 2]]) ** 2
        if self._E is None:
            self._E = acc2
        alpha = min(inp.dt_s / self.window_s, 1.0)
        self._E = self._E + alpha * (acc2 - self._E)
        E = (self._E + self.floor_m_s2**2) ** (self.power / 2.0)
        share = E[0] / (E[0] + E[1])  # the master's share of the roughness → the co-pilot's weight
        lo, hi = self.weight_bounds
        return self.limiter.step(lo + (hi - lo) * share, inp.dt_s)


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

    def step(self, target: np.ndarray | list[float], dt_s: float) -> np.ndarray:
        m = self.max_rate_per_s * dt_s
        if self.value.ndim != 1:
            self.value = self.value + np.clip(np.asarray(target) - self.value, -m, m)
            return self.value.copy()
        # Vectors (one value per axis) in Python floats: on every slave tick numpy's per-call cost dominates.
        tgt = target if isinstance(target, list) else np.asarray(target, dtype=np.float64).tolist()
        new = [
            v + (-m if t - v < -m else m if t - v > m else t - v)
            for v, t in zip(self.value.tolist(), tgt, strict=True)
        ]
        self.value = np.array(new)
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
        self._integral = [0.0, 0.0, 0.0]
        self._prev_error: list[float] | None = None

    def step(self, x_sc: np.ndarray, v_sc: np.ndarray, x_ee: np.ndarray, dt_s: float) -> np.ndarray:
        # Per axis in Python floats, the array form's operations in its order (so the same numbers):
        # at three axes numpy's per-call cost was most of the controller's time.
        g = self.gains
        lim = g.integral_limit_m_s
        e = [s - x for s, x in zip(_floats(x_sc), _floats(x_ee), strict=True)]
        # anti-windup clip of the integral: min(max(·)) as np.clip, NaN passing through as there
        self._integral = [
            min(max(i + g.ki_per_s2 * ei * dt_s, -lim), lim) for i, ei in zip(self._integral, e, strict=True)
        ]
        prev = self._prev_error
        de = [0.0, 0.0, 0.0] if prev is None else [(ei - pi) / dt_s for ei, pi in zip(e, prev, strict=True)]
        self._prev_error = e
        return np.array(
            [
                v + g.kp_per_s * ei + i + g.kd * di
                for v, ei, i, di in zip(_floats(v_sc), e, self._integral, de, strict=True)
            ]
        )


def _floats(x: np.ndarray | list[float]) -> list[float]:
    """Python floats for the PID's per-axis arithmetic (cheaper than numpy on 3-element arrays)."""
    return np.asarray(x, dtype=np.float64).tolist()


def limit_step(x_now_m: np.ndarray, x_target_m: np.ndarray, max_speed_m_s: float, dt_s: float) -> np.ndarray:
    """Shorten the move x_now → x_target so the end effector moves at most max_speed·dt this tick."""
    d = np.asarray(x_target_m) - np.asarray(x_now_m)
    n = float(np.linalg.norm(d))
    cap = max_speed_m_s * dt_s
    return np.asarray(x_target_m) if n <= cap else np.asarray(x_now_m) + d * (cap / n)


def clip_to_box(x_m: np.ndarray, lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
    """Keep a Cartesian target inside the workspace box."""
    return clip(x_m, lo_m, hi_m)
