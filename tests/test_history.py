"""The history restoration (common/history.py): buffer, features, fit, model file, and the live path."""

from __future__ import annotations

import numpy as np
import pytest

from common.control import HistoryRestoration, extrapolate
from common.ddpg import ModelError
from common.history import (
    AGE_POWERS,
    HISTORY_LAGS_S,
    MAX_AGE_S,
    N_BASE,
    HistoryPredictor,
    SentHistory,
    fit_history_predictor,
    history_features,
)
from teleop.envs import RestorationEnv
from teleop.train import history_dataset


def test_sent_history_interpolates_by_send_time_and_ignores_old_messages():
    h = SentHistory()
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.003, 0.02, size=400))  # irregular sender times over ~4.6 s
    for ti in t:
        h.push(ti, (2.0 * ti, -ti, 0.5))  # a ramp: linear interpolation is exact
    h.push(t[-5], (99.0, 99.0, 99.0))  # older than the newest: ignored
    h.push(t[-1], (99.0, 99.0, 99.0))  # a duplicate: ignored
    assert len(h) < 400  # trimmed to about the span
    for lag, x in zip(HISTORY_LAGS_S, h.lagged(), strict=True):
        tt = t[-1] - lag
        assert x == pytest.approx((2.0 * tt, -tt, 0.5), abs=1e-12)
    h2 = SentHistory()
    h2.push(1.0, (1.0, 2.0, 3.0))
    assert h2.lagged() == [(1.0, 2.0, 3.0)] * len(HISTORY_LAGS_S)  # before the oldest: held
    with pytest.raises(ValueError):
        SentHistory().lagged()


def test_features_order_and_age_powers():
    x_lag = np.arange(1.0, len(HISTORY_LAGS_S) + 1)
    F = history_features(np.array(10.0), x_lag, np.array(0.3), np.array(-0.2), 0.5)
    base = np.concatenate([10.0 - x_lag, [0.3, -0.2]])
    assert F.shape == (N_BASE * len(AGE_POWERS),)
    np.testing.assert_allclose(F, np.concatenate([base * 0.5**p for p in AGE_POWERS]))
    F_far = history_features(np.array(10.0), x_lag, np.array(0.3), np.array(-0.2), 7.0)
    np.testing.assert_allclose(F_far, np.concatenate([base * MAX_AGE_S**p for p in AGE_POWERS]))
    assert np.all(history_features(np.array(1.0), x_lag, np.array(1.0), np.array(1.0), 0.0) == 0.0)


def test_fit_recovers_a_known_linear_map():
    rng = np.random.default_rng(1)
    F = rng.normal(size=(5000, N_BASE * len(AGE_POWERS))) * rng.uniform(1e-3, 1.0, size=27)
    beta = rng.normal(size=27)
    y = F @ beta + rng.normal(scale=1e-6, size=5000)
    np.testing.assert_allclose(fit_history_predictor(F, y, ridge=0.0), beta, rtol=1e-3, atol=1e-3)


def test_predictor_fitted_on_few_episodes_beats_extrapolation_on_held_out_ones():
    env = RestorationEnv(mode="ddpg_age", reward_kind="dense", episode_steps=1000)
    F, y = history_dataset(env, range(12))
    coef = fit_history_predictor(F, y, ridge=1e-6)
    errs = {"history": [], "linear": [], "none": []}
    for sd in range(500, 504):
        env.reset(seed=sd)
        s = env.sig
        Ft = history_features(s.X_d[:, 0], s.x_d_lagged, s.X_d[:, 1], s.X_d[:, 2], s.age_s)
        y_t = s.X_mc[:, 0] - s.X_d[:, 0]
        errs["history"].append(np.clip(Ft @ coef, -1, 1) - y_t)
        errs["linear"].append(extrapolate(s.X_d[:, None, :], s.age_s, 1)[:, 0, 0] - s.X_mc[:, 0])
        errs["none"].append(y_t)
    rmse = {k: float(np.sqrt(np.mean(np.concatenate(v) ** 2))) for k, v in errs.items()}
    assert rmse["history"] < 0.5 * min(rmse["linear"], rmse["none"]), rmse


def test_live_restoration_matches_the_training_features():
    """The station's path (observe each message, restore at the tick) computes what training fitted on."""
    rng = np.random.default_rng(2)
    coef = rng.normal(scale=0.1, size=N_BASE * len(AGE_POWERS))
    r = HistoryRestoration(HistoryPredictor(coef=coef))
    t = np.arange(300) * 0.01  # messages sent at 100 Hz
    X = np.zeros((300, 3, 3))
    X[:, :, 0] = np.stack([np.sin(t), np.cos(0.7 * t), 0.1 * t], axis=1)
    X[:, :, 1] = rng.normal(scale=0.1, size=(300, 3))
    X[:, :, 2] = rng.normal(scale=0.1, size=(300, 3))
    for k in range(300):
        r.observe(X[k], t[k])
    lag_ticks = np.rint(np.asarray(HISTORY_LAGS_S) / 0.01).astype(int)
    x_lag = X[299 - lag_ticks, :, 0].T  # (3 axes, n_lags), as teleop.envs indexes the message history
    F = history_features(X[299, :, 0], x_lag, X[299, :, 1], X[299, :, 2], np.full(3, 0.51))
    np.testing.assert_allclose(r.restore(X[299], 0.51)[:, 0], X[299, :, 0] + np.clip(F @ coef, -1, 1))
    np.testing.assert_array_equal(r.restore(X[299], 0.51)[:, 1:], X[299, :, 1:])
    fresh = HistoryRestoration(HistoryPredictor(coef=coef))  # no history yet: the lags read as now
    F0 = history_features(X[5, :, 0], np.repeat(X[5, :, :1], 7, axis=1), X[5, :, 1], X[5, :, 2], 0.2)
    np.testing.assert_allclose(fresh.restore(X[5], 0.2)[:, 0], X[5, :, 0] + np.clip(F0 @ coef, -1, 1))


def test_model_file_round_trip_and_errors(tmp_path):
    p = HistoryPredictor(coef=np.arange(27.0), meta={"episodes": 3})
    p.save(tmp_path / "h.npz")
    q = HistoryPredictor.load(tmp_path / "h.npz")
    np.testing.assert_array_equal(q.coef, p.coef)
    assert q.meta["episodes"] == 3
    with pytest.raises(ModelError, match="nowhere.npz"):
        HistoryPredictor.load(tmp_path / "nowhere.npz")
    np.savez(tmp_path / "bad.npz", coef=np.zeros(5), meta=np.array('{"format": 1}'))
    with pytest.raises(ModelError, match="bad.npz"):
        HistoryPredictor.load(tmp_path / "bad.npz")
