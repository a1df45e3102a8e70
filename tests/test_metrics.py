"""Metrics maths on synthetic signals with known answers."""

from pathlib import Path

import msgspec
import numpy as np
import pytest

from common.metrics import force_errors, oracle_blend, oracle_weights, rmse_3d, rmse_x, zoh


def test_zoh_holds_the_last_sample():
    t = np.array([10, 20, 30])
    v = np.array([[1.0], [2.0], [3.0]])
    out = zoh(t, v, np.array([5, 10, 15, 29, 30, 99]))
    assert np.isnan(out[0, 0])
    assert out[1:, 0].tolist() == [1.0, 1.0, 2.0, 3.0, 3.0]


def test_rmse():
    a = np.zeros((4, 3))
    b = np.array([[3.0, 4.0, 0.0]] * 4)
    assert rmse_x(a, b) == 3.0
    assert rmse_3d(a, b) == 5.0


def test_oracle_blend_finds_the_best_weight():
    t = np.arange(100) * 10_000_000  # 1 s at 100 Hz
    r = np.sin(np.linspace(0, 3, 100))
    m = r + 0.1  # master off by +0.1
    c = r - 0.3  # co-pilot off by −0.3 → w = 0.25 is exact
    out = oracle_blend(t, m, c, r, 0.0, 1.0, 0.5)
    assert np.allclose(out, r)
    clipped = oracle_blend(t, m, c, r, 0.0, 0.1, 0.5)  # bound 0.1: best is the bound
    assert np.allclose(clipped, 0.1 * c + 0.9 * m)
    per_step = oracle_blend(t, m, c, r, 0.0, 1.0, None)
    assert np.allclose(per_step, r)


def test_oracle_weight_is_per_window():
    """Best weight 0.25 in the first 0.5 s, 0.5 in the second: the windowed oracle is exact, one weight
    for the whole second is not. By hand, with d = c − m = −0.4 throughout: the global weight is
    Σ d (r − m) / Σ d² = (50·0.04 + 50·0.08) / (100·0.16) = 0.375, leaving errors 0.1 − 0.15 = −0.05 in the
    first window and 0.2 − 0.15 = +0.05 in the second (RMSE 0.05)."""
    t = np.arange(100) * 10_000_000  # 1 s at 100 Hz: samples 0-49, then 50-99 from t = 0.5 s
    r = np.sin(np.linspace(0, 3, 100))
    first = np.arange(100) < 50
    m = r + np.where(first, 0.1, 0.2)
    c = r - np.where(first, 0.3, 0.2)  # best weight: 0.1 / 0.4 = 0.25, then 0.2 / 0.4 = 0.5
    out = oracle_blend(t, m, c, r, 0.0, 1.0, 0.5)
    worst = float(np.abs(out - r).max())
    assert worst < 1e-12, f"the windowed oracle is off by up to {worst:.3f} (one global weight: 0.05)"
    w = oracle_weights(m, c, r, 0.0, 1.0)
    assert w == pytest.approx(0.375)
    global_err = w * c + (1 - w) * m - r
    assert np.allclose(global_err, np.where(first, -0.05, 0.05))
    assert np.sqrt(np.mean(global_err**2)) == pytest.approx(0.05)
    one_window = oracle_blend(t, m, c, r, 0.0, 1.0, 1.0)  # a window as long as the run: the global weight
    np.testing.assert_allclose(one_window - r, global_err, atol=1e-12)


def test_force_errors():
    measured = np.zeros((4, 3))
    measured[:, 2] = [0.0, 2.0, 4.0, 2.0]
    rendered = measured.copy()
    rendered[:, 2] += 1.0
    e = force_errors(rendered, measured)
    assert e["rmse_n"] == 1.0 and e["nrmse"] == 0.25


def test_offline_loop_figures_are_marked_simulated(tmp_path):
    """Simulated time has no lateness or overruns: an offline run reports null, not a measured 0."""
    from common.scenario import load_scenario
    from teleop.cli import write_metrics
    from teleop.offline import run_offline

    s = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "dual_pilot.toml")
    s = msgspec.structs.replace(s, duration_s=2.0)
    run_offline(s, tmp_path, rerun=False)
    for lp in write_metrics(tmp_path)["loop"].values():
        assert lp["simulated"] is True and lp["overrun_ratio"] is None and lp["missed_ticks"] is None
        assert lp["rate_hz"] == pytest.approx(1.0 / s.control_dt_s) and lp["step_us_p50"] > 0
