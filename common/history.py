"""Restoration from the received history: a linear predictor fitted by least squares (beyond the paper).

The paper's DDPG1 sees one received state, (ẋ_d, ẍ_d); from one state the best a restoration can do is a
Taylor step over the delay, and the Kalman filter's velocity and acceleration are too lagged and noisy for
that to reach far (`linear_extrapolation` and the DDPG agents stay at 0.6–0.8 × `none` at 0.5 s). What the
slave has besides is everything the masters sent before: operators' motions are smooth (a drawn path, an
excursion that rises and falls over seconds), so a few past samples say where the motion is going. Mode
`history_lstsq` predicts the correction

    a = Σ_j Σ_k β_jk · d_k · h^j        (x_mf = x_d + a, as DDPG1 in §II-B)

per axis, weights shared across axes, with h the horizon from the latest state's sample time to now
(clipped to [0, MAX_AGE_S]) and the base features d = (x_d − x_d(s − τ_k) for τ_k in HISTORY_LAGS_S, ẋ_d,
ẍ_d), where s is the latest state's sample time (`MasterCommand.sample_ns`) and x_d(s − τ) the received
position sampled at s − τ. The powers of h let one model serve
any delay: the predictor's coefficients are polynomials in the horizon. β is fitted by ridge least squares
on episodes of the same training environment as `ddpg_age` (teleop/envs.py; `teleop train history`), with
the target x_mc − x_d, and with the master's ticks running late by a random fraction of a millisecond as in
a loaded distributed run (a sharp predictor fitted on exact ticks amplifies that jitter; teleop/train.py
HISTORY_SAMPLE_JITTER_MAX_S). It is learned from data, but by regression, not by reinforcement.

The predictor is sharp (large gains of alternating sign), so it is only trusted on the kind of motion it was
fitted on: `plausible` rejects a history in which the position moved faster than MAX_OPERATOR_SPEED_M_S
over any look-back (a jump, a fault), and the correction is bounded by that speed times the horizon.

Pure code: `SentHistory` keeps the received positions by sender time, `history_features` builds the
features, `HistoryPredictor` holds β (saved as .npz).
"""

from __future__ import annotations

import bisect
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

HISTORY_LAGS_S = (0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0)  # look-back times in sender time
AGE_POWERS = (1, 2, 3)  # the correction is a cubic in the horizon with no constant term (a = 0 at h = 0)
MAX_AGE_S = 1.5  # horizons beyond this are predicted as this (training covers delays up to 1 s + jitter)
MAX_GAP_S = 0.1  # sample-time gap (or 2.5 sender periods, if longer) that breaks the history: start again
MAX_OPERATOR_SPEED_M_S = 0.4
"""The fastest mean speed over a look-back, and |a| ≤ this × horizon. Training episodes move at most about
0.3 m/s (a 0.15 m circle in 6 s plus a 7 cm excursion over 1.5 s); a history faster than this is a jump or a
fault, on which the sharp predictor swung from bound to bound (measured: ±1 m, three reversals, at a 1 s
horizon on a 0.5 m step). With the check it follows the master filter's own ringing: one reversal."""
HISTORY_FORMAT = 1
N_BASE = len(HISTORY_LAGS_S) + 2


def history_features(
    x_now: np.ndarray, x_lagged: np.ndarray, v: np.ndarray, a: np.ndarray, age_s: np.ndarray | float
) -> np.ndarray:
    """Features (…, N_BASE·len(AGE_POWERS)) from positions now (…,), lagged (…, n_lags), ẋ_d, ẍ_d (…,), age.

    Column order: for each power j in AGE_POWERS, the base (d_1 … d_K, ẋ_d, ẍ_d) times h^j."""
    x_now = np.asarray(x_now, dtype=np.float64)
    h = np.minimum(np.asarray(age_s, dtype=np.float64), MAX_AGE_S)[..., None]
    base = np.concatenate(
        [x_now[..., None] - np.asarray(x_lagged, dtype=np.float64), np.stack([v, a], axis=-1)], axis=-1
    )
    return np.concatenate([base * h**p for p in AGE_POWERS], axis=-1)


@dataclass
class HistoryPredictor:
    """β of the history predictor and how it was fitted."""

    coef: np.ndarray  # (N_BASE·len(AGE_POWERS),)
    lags_s: tuple[float, ...] = HISTORY_LAGS_S
    meta: dict = field(default_factory=dict)

    def correction(self, features: np.ndarray) -> np.ndarray:
        """a (m) per feature row, bounded to [−1, 1] m like DDPG1's action (the fit's view; the live path
        also applies the speed bound, `correction_rows`)."""
        return np.clip(np.asarray(features) @ self.coef, -1.0, 1.0)

    def gains_at(self, age_s: float) -> list[float]:
        """c_i(h) = Σ_j β_ji·h^j: the predictor at one horizon is linear in the base features."""
        h = min(float(age_s), MAX_AGE_S)
        beta = self.coef.tolist()
        c = [0.0] * N_BASE
        for j, p in enumerate(AGE_POWERS):
            hp = h**p
            for i in range(N_BASE):
                c[i] += beta[j * N_BASE + i] * hp
        return c

    def correction_rows(
        self, X_d: list[list[float]], lagged: list[tuple[float, float, float]], age_s: float
    ) -> list[float]:
        """`correction(history_features(...))` for one tick's axes in Python floats (the live path; equal
        to `correction` but for the speed bound MAX_OPERATOR_SPEED_M_S × horizon, tests/test_history.py).
        `lagged`: SentHistory.lagged()."""
        c = self.gains_at(age_s)
        n = len(HISTORY_LAGS_S)
        cv, ca = c[n], c[n + 1]
        bound = min(1.0, MAX_OPERATOR_SPEED_M_S * min(max(float(age_s), 0.0), MAX_AGE_S))
        out = []
        for ax, (x, v, a) in enumerate(X_d):
            s = cv * v + ca * a
            for k in range(n):
                s += c[k] * (x - lagged[k][ax])
            out.append(-bound if s < -bound else bound if s > bound else s)
        return out

    @staticmethod
    def plausible(X_d: list[list[float]], lagged: list[tuple[float, float, float]]) -> bool:
        """No axis moved faster than MAX_OPERATOR_SPEED_M_S on average over any look-back."""
        for k, lag in enumerate(HISTORY_LAGS_S):
            reach = MAX_OPERATOR_SPEED_M_S * lag
            past = lagged[k]
            for ax in range(3):
                if abs(X_d[ax][0] - past[ax]) > reach:
                    return False
        return True

    def save(self, path: str | Path) -> None:
        meta = {"format": HISTORY_FORMAT, "kind": "history_lstsq", "lags_s": list(self.lags_s)}
        meta |= {"age_powers": list(AGE_POWERS), "max_age_s": MAX_AGE_S} | self.meta
        np.savez(path, coef=self.coef, meta=np.array(json.dumps(meta)))

    @classmethod
    def load(cls, path: str | Path) -> HistoryPredictor:
        """Read a predictor; ModelError (naming the file) if it is missing or does not fit this code."""
        from common.ddpg import ModelError, read_model_npz

        path = Path(path)
        meta, arrays = read_model_npz(path, "history predictor", "fit it with `teleop train history`")
        if "coef" not in arrays:
            raise ModelError(f"model file {path} is not a history predictor: no coef")
        coef = arrays["coef"]
        want = {"format": HISTORY_FORMAT, "kind": "history_lstsq", "lags_s": list(HISTORY_LAGS_S)}
        want |= {"age_powers": list(AGE_POWERS)}
        for k, v in want.items():
            if meta.get(k) != v:
                raise ModelError(f"{path}: {k} is {meta.get(k)!r}, this code needs {v!r}")
        if coef.shape != (N_BASE * len(AGE_POWERS),):
            raise ModelError(f"{path}: coef has shape {coef.shape}, expected ({N_BASE * len(AGE_POWERS)},)")
        return cls(coef=coef, meta=meta)


def fit_history_predictor(features: np.ndarray, targets: np.ndarray, ridge: float) -> np.ndarray:
    """β minimising Σ (F β − y)² + ridge·n·|S β|² with S the features' RMS scales (ridge in scaled units)."""
    F = np.asarray(features, dtype=np.float64)
    y = np.asarray(targets, dtype=np.float64)
    scale = np.sqrt(np.mean(F**2, axis=0)) + 1e-12
    A = F / scale
    beta = np.linalg.solve(A.T @ A + ridge * len(y) * np.eye(A.shape[1]), A.T @ y)
    return beta / scale


class SentHistory:
    """Received positions (3,) by the sender's sample time (s), one unbroken stretch of them.

    Lookups interpolate linearly between the samples around s − τ. A sample that is not newer than the
    newest (the sender's clock stepped back) or that follows it by more than MAX_GAP_S or 2.5 of the
    sender's last sample intervals, whichever is longer (an outage, a
    restart) starts the history again: the stretch before it belongs to another session or is too old to
    interpolate across. `full` says whether the stretch reaches back to the longest lag; until then the
    restoration does not use it. Kept: everything within `keep_s` of the newest sample (trimmed in halves,
    amortised O(1))."""

    def __init__(self, keep_s: float = max(HISTORY_LAGS_S) + 0.2) -> None:
        self.keep_s = float(keep_s)
        self.t_s: list[float] = []
        self.x: list[tuple[float, float, float]] = []
        self.restarts = 0  # how often the stretch was broken (after its first sample)

    def clear(self) -> None:
        self.t_s.clear()
        self.x.clear()

    def push(self, sample_s: float, x_m) -> None:
        t = float(sample_s)
        if self.t_s:
            gap = t - self.t_s[-1]
            last = self.t_s[-1] - self.t_s[-2] if len(self.t_s) > 1 else 0.0
            if not 0.0 < gap <= max(MAX_GAP_S, 2.5 * last):
                self.clear()
                self.restarts += 1
        self.t_s.append(t)
        self.x.append((float(x_m[0]), float(x_m[1]), float(x_m[2])))
        if len(self.t_s) > 64 and self.t_s[len(self.t_s) // 2] < t - self.keep_s:
            half = len(self.t_s) // 2
            del self.t_s[:half], self.x[:half]

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def full(self) -> bool:
        """The stretch covers the longest lag (the predictor was fitted on full histories only)."""
        return bool(self.t_s) and self.t_s[-1] - self.t_s[0] >= max(HISTORY_LAGS_S) - 1e-9

    def lagged(self, lags_s: tuple[float, ...] = HISTORY_LAGS_S) -> list[tuple[float, float, float]]:
        """Position at (newest sample time − τ) for each τ; empty history: an error."""
        if not self.t_s:
            raise ValueError("no received sample yet")
        t_new = self.t_s[-1]
        return [self.at(t_new - lag) for lag in lags_s]

    def at(self, t: float) -> tuple[float, float, float]:
        """Position at sender time t, interpolated; held at the ends; empty history: an error."""
        ts, xs = self.t_s, self.x
        if not ts:
            raise ValueError("no received sample yet")
        i = bisect.bisect_right(ts, t)
        if i == 0:
            return xs[0]
        if i == len(ts):
            return xs[-1]
        t0, t1 = ts[i - 1], ts[i]
        w = (t - t0) / (t1 - t0)
        a, b = xs[i - 1], xs[i]
        return (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))
