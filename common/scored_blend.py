"""Restoration `scored_blend`: predictors blended by how well they predicted the pilot lately. Pure code.

Every restoration predicts where the master command X_mc is now from what has arrived: X_d, sampled a
horizon h ago. None of them knows the delay, but the slave can still grade them: a prediction made at
slave time t is for the master's sample time t (the stations share the clock), and once the master's
states reach past t, the received history holds the truth for it. So each tick the slave

1. asks each predictor P_i for its correction a_i (x_mf = x_d + a_i, as DDPG1 in §II-B): `none` (a = 0),
   `secant` (h times the velocity of the received positions over the last SECANT_S) and `history` (the
   least-squares predictor of common/history.py, while its history is full and plausible);
2. grades the predictions whose time the history now covers, e_i = |x_i(t) − x_mc(t)|², in an
   exponentially weighted mean m_i over the last SCORE_WINDOW_S of graded predictions;
3. weighs them w_i ∝ (m_i + ε)^−POWER over the available predictors, ε = SCORE_FLOOR_M² (before any
   grade: half `none`, half `secant`);
4. bounds the correction by what was observed: |a| ≤ GROWTH × |x_d − x_d(s − h)|, the pilot's own motion
   over the same horizon just before, and ≤ HAND_MAX_SPEED_M_S·h. A prediction never runs much further
   ahead than the pilot ran in the same time; this is what stops the ringing at a gesture's start and
   stop, where every predictor is still extrapolating motion that has ended;
5. moves X_mf by a change of weights (or of the predictor set) by at most `max_switch_m_s`·dt per tick:
   the output continues the previous tick's mixture on this tick's predictions (a predictor that has
   just dropped out at its last value), and moves toward the new mixture by at most that step;
6. gives X_mf the velocity and acceleration of its own position: ẋ_mf is the backward difference of
   x_mf over VEL_WINDOW_S, ẍ_mf that of ẋ_mf over ACC_WINDOW_S, so the PID's feed-forward is the motion
   it is asked to follow, not the velocity of X_d from h ago (a one-tick difference would pass the
   history predictor's tick-to-tick jitter on to the pen in contact; docs/DESIGN.md §3), each clipped
   to what a hand can do (HAND_MAX_SPEED_M_S, HAND_MAX_ACCEL_M_S2).

The master's Kalman velocity ẋ_d is no predictor here: on recorded human motion, linear extrapolation
with it is worse than not restoring at all (1.2–1.3× `none` on the tuning recordings), and blending it
in cost accuracy there. The constants were chosen on the tuning part of the recorded human motion
(data/human_motion) and on replicate seeds 101–103 of the shipped scenarios; nothing was tuned on the
sets `teleop report` reports (teleop/restoration_eval.py).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from common.history import MAX_AGE_S, HistoryPredictor, SentHistory
from common.messages import MasterCommand

HAND_MAX_SPEED_M_S = 1.9
"""Peak hand speed of a fast, deliberate arm movement: the minimum-jerk profile of Flash & Hogan (1985),
peak v = 1.875·D/T, for a 0.5 m reach in 0.5 s; measured reaching profiles are bell-shaped and invariant
with speed (Atkeson & Hollerbach, J. Neurosci. 5(9), 1985). A correction beyond HAND_MAX_SPEED_M_S·h asks
the robot to be where no hand could have gone."""
HAND_MAX_ACCEL_M_S2 = 11.5
"""Peak hand acceleration of the same movement, 5.77·D/T² (Flash & Hogan 1985)."""

PREDICTORS = ("none", "secant", "history")
SECANT_S = 0.05
SCORE_WINDOW_S = 1.0
SCORE_FLOOR_M = 1e-4
POWER = 2.0
GROWTH = 2.0
VEL_WINDOW_S = 0.1
ACC_WINDOW_S = 0.05
ACC_WINDOW_NS = int(round(ACC_WINDOW_S * 1e9))  # windows in integer ns: floats near 1.8e18 ns step by 256
PENDING_MAX = 4096  # predictions awaiting their grade (1 s at 1 kHz is 1000)


class ScoredBlendRestoration:
    """`scored_blend`: the predictors of the module docstring, blended by their graded recent accuracy."""

    name = "scored_blend"

    def __init__(
        self,
        predictor: HistoryPredictor,
        max_switch_m_s: float,
        control_dt_s: float,
        model_path: str | None = None,
        *,
        score_window_s: float = SCORE_WINDOW_S,
        power: float = POWER,
        growth: float = GROWTH,
        secant_s: float = SECANT_S,
        vel_window_s: float = VEL_WINDOW_S,
    ) -> None:
        if not (max_switch_m_s > 0 and control_dt_s > 0 and score_window_s > 0 and secant_s > 0):
            raise ValueError("max_switch_m_s, control_dt_s, score_window_s and secant_s must be > 0")
        self.predictor = predictor
        self.model_path = model_path
        self.max_switch_m = max_switch_m_s * control_dt_s
        self.dt_s = control_dt_s
        self.alpha = min(1.0, control_dt_s / score_window_s)
        self.power = power
        self.growth = growth
        self.secant_s = secant_s
        self.vel_window_ns = int(round(vel_window_s * 1e9))
        self.history = SentHistory(keep_s=MAX_AGE_S + 1.5)
        self._epoch: int | None = None
        self._publish_lag_s = 0.0
        self._send_ns = 0
        self.pending: deque[tuple[float, list[list[float] | None]]] = deque()
        self.mse: list[float | None] = [None] * len(PREDICTORS)
        self.weights = _prior()
        self.using_history = False
        self._a_prev: list[list[float] | None] = [None] * len(PREDICTORS)  # last correction per predictor
        self._w_eff: list[float] = [0.0] * len(PREDICTORS)
        self._residual = [0.0, 0.0, 0.0]
        self._last_ns: int | None = None
        self._x_hist: deque[tuple[int, list[float]]] = deque()  # (ns, x_mf) over vel_window_s
        self._v_hist: deque[tuple[int, list[float]]] = deque()  # (ns, ẋ_mf) over ACC_WINDOW_S
        self.last_switch_m = 0.0  # the switch part of the last tick's move (≤ max_switch_m)
        self.last_switch_wanted_m = 0.0  # what the change of weights asked for, before the limit

    def reset_output(self) -> None:
        """Forget the output's continuity (a hold or a new session): the next tick starts afresh."""
        self._w_eff = [0.0] * len(PREDICTORS)
        self._residual = [0.0, 0.0, 0.0]
        self._a_prev = [None] * len(PREDICTORS)
        self._last_ns = None
        self._x_hist.clear()
        self._v_hist.clear()

    def observe(self, msg: MasterCommand) -> None:
        if msg.epoch != self._epoch:  # a restarted master: its old history and grades are another session's
            self.history.clear()
            self.pending.clear()
            self.mse = [None] * len(PREDICTORS)
            self.reset_output()
            self._epoch = msg.epoch
        sample_ns = msg.sample_ns or msg.send_ns
        self._publish_lag_s = (msg.send_ns - sample_ns) * 1e-9
        self._send_ns = msg.send_ns
        self.history.push(sample_ns * 1e-9, [axis[0] for axis in msg.state_m])
        self._grade()

    def _grade(self) -> None:
        """Grade every pending prediction whose time the received history now covers."""
        h = self.history
        if not h.t_s:
            return
        newest, oldest = h.t_s[-1], h.t_s[0]
        a = self.alpha
        while self.pending and self.pending[0][0] <= newest:
            t, preds = self.pending.popleft()
            if t < oldest:  # from before the history's current stretch: nothing to grade it against
                continue
            truth = h.at(t)
            for i, p in enumerate(preds):
                if p is None:
                    continue
                e = (p[0] - truth[0]) ** 2 + (p[1] - truth[1]) ** 2 + (p[2] - truth[2]) ** 2
                m = self.mse[i]
                self.mse[i] = e if m is None else m + a * (e - m)

    def _target_weights(self, available: list[bool]) -> list[float]:
        graded = [m is not None and ok for m, ok in zip(self.mse, available, strict=True)]
        if not any(graded):
            return _prior()
        eps = SCORE_FLOOR_M**2
        raw = [(m + eps) ** -self.power if g else 0.0 for m, g in zip(self.mse, graded, strict=True)]
        total = sum(raw)
        return [r / total for r in raw]

    def restore(self, X_d: np.ndarray, age_s: float) -> np.ndarray:
        horizon_s = min(max(float(age_s) + self._publish_lag_s, 0.0), MAX_AGE_S)
        now_ns = self._send_ns + int(round(float(age_s) * 1e9))  # integers: 1e-9 s exact at any epoch
        t_now = now_ns * 1e-9
        if self._last_ns is not None and not 0 < now_ns - self._last_ns <= 3.0 * self.dt_s * 1e9:
            self.reset_output()  # a hold, a restart or a clock step: no continuity to keep
        rows = np.asarray(X_d, dtype=np.float64).tolist()
        x_d = [r[0] for r in rows]
        v_d = [r[1] for r in rows]
        h = self.history
        lagged = h.lagged() if h.full else None
        hist_ok = lagged is not None and self.predictor.plausible(rows, lagged)
        self.using_history = hist_ok
        secant = None  # ẋ from the received positions themselves, over the last SECANT_S
        if h.t_s and h.t_s[-1] - h.t_s[0] >= self.secant_s:
            back = h.at(h.t_s[-1] - self.secant_s)
            secant = [(x - b) * horizon_s / self.secant_s for x, b in zip(x_d, back, strict=True)]
        a: list[list[float] | None] = [
            [0.0, 0.0, 0.0],
            secant,
            self.predictor.correction_rows(rows, lagged, horizon_s) if hist_ok else None,
        ]
        # 4. the bound: no further ahead than the pilot moved over the same horizon just before
        if h.t_s:
            span_s = min(horizon_s, h.t_s[-1] - h.t_s[0])  # a young history: its mean speed over the horizon
            past = h.at(h.t_s[-1] - span_s)
            moved = math.sqrt(sum((x - p) ** 2 for x, p in zip(x_d, past, strict=True)))
            moved *= horizon_s / span_s if span_s > 0 else 0.0
            reach = min(self.growth * moved, HAND_MAX_SPEED_M_S * horizon_s)
        else:
            reach = 0.0
        w_tgt = self._target_weights([p is not None for p in a])
        self.weights = w_tgt
        desired = [sum(w * p[ax] for w, p in zip(w_tgt, a, strict=True) if p is not None) for ax in range(3)]
        # 5. continue last tick's mixture on this tick's predictions (a vanished one at its last value)
        cont = list(self._residual)
        for i, w in enumerate(self._w_eff):
            p = a[i] if a[i] is not None else self._a_prev[i]
            if w and p is not None:
                cont = [c + w * p[ax] for ax, c in enumerate(cont)]
        first = self._last_ns is None
        if first:
            out = desired
        else:
            step = [d - c for d, c in zip(desired, cont, strict=True)]
            n = math.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2)
            k = 1.0 if n <= self.max_switch_m else self.max_switch_m / n
            out = [c + k * s for c, s in zip(cont, step, strict=True)]
            self.last_switch_m = k * n
            self.last_switch_wanted_m = n
        self._residual = [o - d for o, d in zip(out, desired, strict=True)]
        self._w_eff = w_tgt
        self._a_prev = [p if p is not None else q for p, q in zip(a, self._a_prev, strict=True)]
        out = _bounded(out, reach)  # 4. applied last: a hard bound
        x_mf = [x + o for x, o in zip(x_d, out, strict=True)]
        # remember the prediction of each predictor for grading, bounded as the output is
        preds = [
            None if p is None else [x + q for x, q in zip(x_d, _bounded(p, reach), strict=True)] for p in a
        ]
        self.pending.append((t_now, preds))
        if len(self.pending) > PENDING_MAX:
            self.pending.popleft()
        # 6. the velocity and acceleration of the restored position itself
        v = _backward_difference(self._x_hist, now_ns, x_mf, self.vel_window_ns) or v_d
        acc = _backward_difference(self._v_hist, now_ns, v, ACC_WINDOW_NS) or [0.0, 0.0, 0.0]
        # never a feed-forward no hand could produce (a fault in the stream, not a pilot)
        v = [max(-HAND_MAX_SPEED_M_S, min(HAND_MAX_SPEED_M_S, c)) for c in v]
        acc = [max(-HAND_MAX_ACCEL_M_S2, min(HAND_MAX_ACCEL_M_S2, c)) for c in acc]
        self._last_ns = now_ns
        return np.array([[x_mf[ax], v[ax], acc[ax]] for ax in range(3)])


def _bounded(a: list[float], reach: float) -> list[float]:
    """`a` scaled down, if need be, to length `reach` (its direction kept)."""
    n = math.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
    if n <= reach:
        return a
    k = reach / n
    return [k * a[0], k * a[1], k * a[2]]


def _prior() -> list[float]:
    """The weights before any prediction is graded: half `none`, half `secant`."""
    return [0.5 if name in ("none", "secant") else 0.0 for name in PREDICTORS]


def _backward_difference(
    hist: deque[tuple[int, list[float]]], now_ns: int, value: list[float], window_ns: int
) -> list[float] | None:
    """(value − value at the start of the window) / its length, the window reaching back `window_ns` over
    the kept samples (shorter at a start); appends `value`. None while there is no earlier sample."""
    while hist and hist[0][0] < now_ns - window_ns:
        hist.popleft()
    out = None
    if hist:
        t0, old = hist[0]
        span_s = (now_ns - t0) * 1e-9
        out = [(x - y) / span_s for x, y in zip(value, old, strict=True)] if span_s > 0 else None
    hist.append((now_ns, value))
    return out
