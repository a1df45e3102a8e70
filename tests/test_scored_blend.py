"""The `scored_blend` restoration: grading, the bound, bounded switches, consistent derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.history import HistoryPredictor
from common.messages import MasterCommand
from common.provenance import MODELS_DIR
from common.scored_blend import PREDICTORS, VEL_WINDOW_S, ScoredBlendRestoration

DT_S = 0.01
DELAY_S = 0.5
MAX_SWITCH_M_S = 0.25


def _blend() -> ScoredBlendRestoration:
    pred = HistoryPredictor.load(MODELS_DIR / "restoration_history_lstsq.npz")
    return ScoredBlendRestoration(pred, MAX_SWITCH_M_S, DT_S)


def _state(x_m: float, v_m_s: float) -> list[list[float]]:
    return [[x_m, v_m_s, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]


def drive(r: ScoredBlendRestoration, x_of_t, duration_s: float, epoch: int = 1, t0_s: float = 1.0):
    """Send x(t) every tick, delivered DELAY_S later; restore every tick. Rows: (t, x_mc, x_d, X_mf)."""
    n = int(round(duration_s / DT_S))
    sent = []
    rows = []
    latest = None
    k_next = 0
    for k in range(n):
        t = t0_s + k * DT_S
        x = x_of_t(t)
        v = (x_of_t(t) - x_of_t(t - DT_S)) / DT_S
        t_ns = int(round(t * 1e9))
        sent.append(MasterCommand(station="m", epoch=epoch, seq=k, send_ns=t_ns, sample_ns=t_ns,
                                  state_m=_state(x, v), n_operators=1))  # fmt: skip
        while k_next < len(sent) and sent[k_next].send_ns <= t_ns - int(DELAY_S * 1e9):
            latest = sent[k_next]
            r.observe(latest)
            k_next += 1
        if latest is None:
            continue
        X_d = np.array(latest.state_m)
        age_s = (t_ns - latest.send_ns) * 1e-9
        rows.append((t, x, X_d[0, 0], r.restore(X_d, age_s)))
    return rows


def test_the_predictor_that_was_right_gets_the_weight():
    """Constant velocity: `secant` is exact and `none` is off by v·h, so grading favours `secant` and the
    restored command lands on X_mc."""
    r = _blend()
    rows = drive(r, lambda t: 0.5 + 0.05 * t, 4.0)
    w = dict(zip(PREDICTORS, r.weights, strict=True))
    assert w["none"] < 0.01
    assert w["secant"] + w["history"] > 0.99
    t, x_mc, x_d, X_mf = rows[-1]
    assert abs(x_mc - x_d) == pytest.approx(0.05 * DELAY_S, rel=0.05)  # none is 25 mm off
    assert abs(X_mf[0, 0] - x_mc) < 1e-3


def test_at_rest_nothing_is_predicted():
    """A pilot who holds still: every predictor says 0, and the bound (|a| ≤ 2 × the motion over the
    horizon) keeps tremor-free rest exactly at rest."""
    r = _blend()
    rows = drive(r, lambda t: 0.55, 3.0)
    assert all(row[3][0, 0] == 0.55 for row in rows)


def _min_jerk(t: float, start_s: float, dur_s: float, dist_m: float) -> float:
    s = min(max((t - start_s) / dur_s, 0.0), 1.0)
    return 0.5 + dist_m * (10 * s**3 - 15 * s**4 + 6 * s**5)


@pytest.mark.parametrize("duration_s", [0.8, 2.0])
def test_a_reach_that_starts_and_stops_peaks_below_not_restoring(duration_s):
    """A 12 cm min-jerk reach between rests, over 0.8 s (faster than the 0.5 s delay lets anything see) and
    2 s: the restored error's peak and RMS stay below the uncompensated ones, and X_mf comes to rest on
    the pilot. (It does pass the stop point for a while: no causal predictor sees a stop before it
    arrives; docs/DESIGN.md §3 gives the measured overshoot.)"""
    r = _blend()
    rows = drive(r, lambda t: _min_jerk(t, 3.0, duration_s, 0.12), 8.0)
    err = np.array([row[3][0, 0] - row[1] for row in rows])
    none = np.array([row[2] - row[1] for row in rows])
    assert np.max(np.abs(err)) < np.max(np.abs(none))
    assert np.sqrt(np.mean(err**2)) < np.sqrt(np.mean(none**2))
    assert abs(rows[-1][3][0, 0] - 0.62) < 1e-6


def test_a_change_of_predictor_moves_x_mf_by_at_most_the_speed_limit_per_tick():
    """A jump in the master's path makes the history implausible (it drops out at once): the switch is
    spread over ticks, each moving X_mf by at most max_ee_speed_m_s·dt beyond the mixture's own motion."""
    r = _blend()
    bound = MAX_SWITCH_M_S * DT_S
    switches, wanted = [], []
    original = r.restore

    def restore(X_d, age_s):
        X = original(X_d, age_s)
        switches.append(r.last_switch_m)
        wanted.append(r.last_switch_wanted_m)
        return X

    r.restore = restore
    drive(r, lambda t: 0.5 + 0.1 * math.sin(t) + (0.05 if t > 4.0 else 0.0), 7.0)
    assert max(switches) <= bound + 1e-12
    assert max(wanted) > 2 * bound  # the jump did ask for a larger switch: the limiter acted


def test_the_restored_velocity_is_the_backward_difference_of_the_restored_position():
    r = _blend()
    rows = drive(r, lambda t: 0.5 + 0.08 * math.sin(1.3 * t), 5.0)
    x = np.array([row[3][0, 0] for row in rows])
    v = np.array([row[3][0, 1] for row in rows])
    k = int(round(VEL_WINDOW_S / DT_S))
    np.testing.assert_allclose(v[k:], (x[k:] - x[:-k]) / (k * DT_S), rtol=0, atol=1e-9)


def test_a_new_master_epoch_starts_from_scratch():
    r = _blend()
    drive(r, lambda t: 0.5 + 0.05 * t, 3.0)
    assert r.mse[0] is not None
    r.observe(MasterCommand(station="m", epoch=2, seq=0, send_ns=int(9e9), sample_ns=int(9e9),
                            state_m=_state(0.5, 0.0), n_operators=1))  # fmt: skip
    assert r.mse == [None] * len(PREDICTORS)
    assert len(r.history) == 1 and not r.pending
