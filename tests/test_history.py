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
    MAX_OPERATOR_SPEED_M_S,
    N_BASE,
    HistoryPredictor,
    SentHistory,
    fit_history_predictor,
    history_features,
)
from common.kalman import FusionKalman, make_preset
from common.messages import MasterCommand
from common.provenance import MODELS_DIR
from teleop.envs import EpisodeSpec, RestorationEnv, simulate_episode
from teleop.train import history_dataset

SHIPPED = MODELS_DIR / "restoration_history_lstsq.npz"


def test_sent_history_interpolates_and_restarts_on_gaps_and_clock_steps():
    h = SentHistory()
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.003, 0.02, size=400))  # irregular sender times over ~4.6 s
    for ti in t:
        h.push(ti, (2.0 * ti, -ti, 0.5))  # a ramp: linear interpolation is exact
    assert h.full and h.restarts == 0 and len(h) < 400  # trimmed to about the span
    for lag, x in zip(HISTORY_LAGS_S, h.lagged(), strict=True):
        tt = t[-1] - lag
        assert x == pytest.approx((2.0 * tt, -tt, 0.5), abs=1e-12)
    h.push(t[-1] + 0.5, (0.0, 0.0, 0.0))  # a 0.5 s outage: the stretch starts again
    assert len(h) == 1 and not h.full and h.restarts == 1
    h.push(t[-1] + 0.4, (0.0, 0.0, 0.0))  # the sender's clock stepped back: again
    assert len(h) == 1 and h.restarts == 2
    with pytest.raises(ValueError):
        SentHistory().lagged()


def msg(epoch: int, seq: int, sample_s: float, x: float, v: float = 0.0, publish_lag_s: float = 0.0):
    sample_ns = int(round(sample_s * 1e9))
    return MasterCommand(
        station="master",
        epoch=epoch,
        seq=seq,
        send_ns=sample_ns + int(round(publish_lag_s * 1e9)),
        sample_ns=sample_ns,
        state_m=[[x, v, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0]],
        n_operators=2,
    )


def test_restoration_extrapolates_until_a_full_second_and_restarts_with_the_master():
    r = HistoryRestoration(HistoryPredictor.load(SHIPPED))
    t0 = 100.0
    for k in range(60):  # 0.6 s of a moving master: not yet a full history
        m = msg(1, k, t0 + 0.01 * k, 0.5 + 0.05 * 0.01 * k, v=0.05)
        r.observe(m)
        X = np.asarray(m.state_m)
        np.testing.assert_allclose(r.restore(X, 0.5), extrapolate(X, 0.5, order=1))
    for k in range(60, 160):
        r.observe(msg(1, k, t0 + 0.01 * k, 0.5 + 0.05 * 0.01 * k, v=0.05))
    assert r.history.full
    r.observe(msg(2, 0, t0 + 1.61, 0.3))  # a restarted master (new epoch): its history starts again
    assert len(r.history) == 1 and not r.history.full


@pytest.mark.parametrize("horizon_s", [0.5, 1.0])
def test_a_step_in_the_input_gives_a_bounded_correction_without_bang_bang(horizon_s):
    """A 0.5 m step in the master command (a fault): the correction stays within the operator-speed bound
    and reverses at most once (the master filter's own overshoot), instead of swinging between ±bound."""
    r = HistoryRestoration(HistoryPredictor.load(SHIPPED))
    kf = FusionKalman(make_preset("paper", 0.01), n_obs=1, control_dt_s=0.01, n_axes=3)
    a = []
    for k in range(500):
        X = kf.step(np.array([[0.5 + (0.5 if k >= 250 else 0.0), 0.0, 0.2]]))
        r.observe(_state_msg(k, X))
        if k >= 150:
            a.append(r.restore(X, horizon_s)[0, 0] - X[0, 0])
    a = np.array(a)
    bound = MAX_OPERATOR_SPEED_M_S * horizon_s
    assert np.abs(a).max() <= bound + 1e-12
    big = a[np.abs(a) > 0.05]
    assert len(big) > 0 and np.sum(np.diff(np.sign(big)) != 0) <= 1, np.round(big, 2)


def test_the_horizon_runs_from_the_sample_time_and_is_clamped():
    """A command published 0.2 s after it was sampled and 0.3 s old is 0.5 s ahead of its state; a sender
    clock that makes the horizon negative or huge is clamped to [0, MAX_AGE_S]."""

    def run(publish_lag_s: float, age_s: float) -> np.ndarray:
        r = HistoryRestoration(HistoryPredictor.load(SHIPPED))
        for k in range(150):
            X = np.zeros((3, 3))
            X[0] = [0.5 + 0.05 * np.sin(0.6 * 0.01 * k), 0.03 * np.cos(0.6 * 0.01 * k), 0.0]
            r.observe(msg(1, k, 0.01 * k, X[0, 0], X[0, 1], publish_lag_s=publish_lag_s))
        assert r.history.full
        return r.restore(X, age_s)

    np.testing.assert_allclose(run(0.2, 0.3), run(0.0, 0.5))
    np.testing.assert_allclose(run(0.0, -5.0), run(0.0, 0.0))
    np.testing.assert_allclose(run(0.0, 3600.0), run(0.0, MAX_AGE_S))


def _state_msg(k: int, X: np.ndarray) -> MasterCommand:
    return MasterCommand(
        station="master",
        epoch=1,
        seq=k,
        send_ns=10**9 + k * 10**7,
        sample_ns=10**9 + k * 10**7,
        state_m=X.tolist(),
        n_operators=1,
    )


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


@pytest.mark.parametrize("sample_jitter_s", [0.0, 6e-4], ids=["exact-ticks", "late-ticks"])
def test_live_restoration_matches_the_training_features(sample_jitter_s):
    """The station's path (observe each command, restore at the tick) computes what training fitted on:
    an episode of the training environment with a constant 0.5 s delay (one new message per tick), with
    exact and with late master ticks (then the history is looked up by sample time)."""
    sig = simulate_episode(EpisodeSpec(delay_s=0.5, sample_jitter_s=sample_jitter_s), 600)
    pred = HistoryPredictor.load(SHIPPED)
    r = HistoryRestoration(pred)
    F = history_features(sig.X_d[:, 0], sig.x_d_lagged, sig.X_d[:, 1], sig.X_d[:, 2], sig.age_s)
    bound = MAX_OPERATOR_SPEED_M_S * sig.age_s
    want = np.clip(F @ pred.coef, -bound, bound)
    n_checked = 0
    for j in range(len(sig.t_s)):
        sample_s = sig.t_s[j] - sig.age_s[j]  # the horizon runs from the latest message's sample time
        X = np.zeros((3, 3))
        X[0] = sig.X_d[j]  # the episode's axis as x
        r.observe(_state_msg_at(j, sample_s, X))
        if r.history.full:
            got = r.restore(X, float(sig.age_s[j]))[0, 0] - X[0, 0]
            assert got == pytest.approx(want[j], abs=1e-6)
            n_checked += 1
    assert n_checked > 400
    assert (np.ptp(sig.age_s) > 1e-4) == (sample_jitter_s > 0)


def _state_msg_at(seq: int, sample_s: float, X: np.ndarray) -> MasterCommand:
    ns = int(round(sample_s * 1e9))
    return MasterCommand(
        station="master", epoch=1, seq=seq, send_ns=ns, sample_ns=ns, state_m=X.tolist(), n_operators=1
    )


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


def test_train_history_command_writes_a_model_the_slave_loads(tmp_path):
    import json

    from slave_station.config import SlaveConfig, make_restoration
    from teleop.cli import main
    from teleop.train import HISTORY_RIDGE

    out = tmp_path / "models"
    assert main(["train", "history", "--out", str(out), "--episodes", "4"]) == 0
    e = json.loads((out / "history_training.json").read_text())["history_lstsq"]
    assert e["episodes"] == 4 and e["samples"] == 4 * 2000 and e["ridge"] == HISTORY_RIDGE
    assert 0.0 < e["eval"]["rmse_m"] < e["eval"]["baselines_rmse_m"]["none"]  # it learned something
    r = make_restoration(
        SlaveConfig(restoration="history_lstsq", restoration_model=str(out / "restoration_history_lstsq.npz"))
    )
    assert r.name == "history_lstsq" and r.predictor.meta["episodes"] == 4


def test_the_slave_records_when_the_history_predictor_ran(tmp_path):
    """Offline triple pilot with history_lstsq: the fallback covers the start, the predictor the rest."""
    import logging

    from common.scenario import load_scenario
    from common.signals import read_signals
    from teleop.offline import run_offline
    from teleop.report import variant

    logging.getLogger("teleop").setLevel(logging.WARNING)
    s = load_scenario(MODELS_DIR.parent / "scenarios" / "triple_pilot.toml")
    s = variant(s, duration_s=5.0, **{"restoration.mode": "history_lstsq"})
    run_offline(s, tmp_path / "run", rerun=False)
    t, used = read_signals(tmp_path / "run")["slave"].get("restoration_history_used")
    used = used[:, 0]
    assert used[0] == 0.0 and used[-1] == 1.0  # no history at the first command; a full one at the end
    assert 0.3 < used.mean() < 1.0, used.mean()
