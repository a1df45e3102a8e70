"""Slave control maths: restoration, Eq. 13 blend, PID and limits."""

import numpy as np
import pytest

from common.control import (
    CartesianPid,
    FixedArbitration,
    LinearExtrapolation,
    NoRestoration,
    PidGains,
    RateLimiter,
    blend,
    clip_to_box,
    extrapolate,
    limit_step,
)


def state(x, v, a=0.0):
    X = np.zeros((3, 3))
    X[:, 0], X[:, 1], X[:, 2] = x, v, a
    return X


def test_restorations():
    X = state([1.0, 2.0, 3.0], [0.1, -0.2, 0.0], [1.0, 0.0, 0.0])
    assert np.array_equal(NoRestoration().restore(X, 0.5), X)
    lin = LinearExtrapolation().restore(X, 0.5)
    assert np.allclose(lin[:, 0], [1.05, 1.9, 3.0])
    quad = extrapolate(X, 0.5, order=2)
    assert np.allclose(quad[:, 0], [1.05 + 0.125, 1.9, 3.0])
    assert np.allclose(quad[:, 1], [0.6, -0.2, 0.0])
    with pytest.raises(ValueError):
        extrapolate(X, 0.5, order=3)


def test_linear_extrapolation_removes_the_delay_of_a_ramp():
    v, delay = 0.07, 0.5
    X_d = state([0.3 - v * delay] * 3, [v] * 3)  # what was sent `delay` ago
    assert np.allclose(LinearExtrapolation().restore(X_d, delay)[:, 0], 0.3)


def test_blend_eq13():
    c, m = state([1.0, 1.0, 1.0], [1.0] * 3), state([0.0] * 3, [0.0] * 3)
    X = blend(np.array([0.0, 0.25, 1.0]), c, m)
    assert np.allclose(X[:, 0], [0.0, 0.25, 1.0]) and np.allclose(X[:, 1], [0.0, 0.25, 1.0])
    assert np.allclose(FixedArbitration(0.3).weights(None), 0.3)
    with pytest.raises(ValueError):
        FixedArbitration(1.5)


def test_rate_limiter():
    r = RateLimiter(0.5, max_rate_per_s=2.0)
    assert np.allclose(r.step(np.array(1.0), 0.01), 0.52)
    for _ in range(100):
        r.step(np.array(1.0), 0.01)
    assert np.allclose(r.value, 1.0)


def test_pid_converges_on_a_perfect_plant():
    pid, x, dt = CartesianPid(), np.zeros(3), 0.01
    for k in range(300):
        t = k * dt
        ref, vref = np.array([0.1 * t, 0.05, 0.0]), np.array([0.1, 0.0, 0.0])
        x = x + pid.step(ref, vref, x, dt) * dt
    assert np.allclose(x, [0.1 * 3.0, 0.05, 0.0], atol=2e-3)


def _hold_against_a_drift(gains: PidGains, drift_m_s: float = -0.02, n: int = 1500) -> float:
    """Hold x = 0.05 m for n ticks of 10 ms on a plant that drifts at a constant speed: ẋ = v_cmd + drift.
    Returns the final error x_sc − x_ee."""
    pid, x, dt = CartesianPid(gains), np.full(3, 0.05), 0.01
    ref, vref = np.full(3, 0.05), np.zeros(3)
    for _ in range(n):
        x = x + (pid.step(ref, vref, x, dt) + drift_m_s) * dt
    return float(ref[0] - x[0])


def test_pid_integral_removes_a_steady_drift():
    """P alone leaves e = −drift / Kp (0.5 mm here); the integral takes it to zero."""
    p_only = _hold_against_a_drift(PidGains(ki_per_s2=0.0))
    assert p_only == pytest.approx(0.02 / 40.0, rel=1e-6), p_only  # the P-only steady state
    pid = _hold_against_a_drift(PidGains())
    assert abs(pid) < 1e-6, f"the integral left a {pid:.2e} m error (P only: {p_only:.2e} m)"


def test_pid_terms_by_hand():
    """One P, I and D term per axis, by hand: Kp = 2 /s, Ki = 10 /s², Kd = 0.5, the integral clipped at
    ±0.05 m/s (axis z), no D on the first tick."""
    pid, dt = CartesianPid(PidGains(kp_per_s=2.0, ki_per_s2=10.0, kd=0.5, integral_limit_m_s=0.05)), 0.01
    v_sc = np.array([0.1, 0.0, 0.0])
    # tick 1: e = (0.01, −0.02, −1); ∫ = Ki·e·dt = (0.001, −0.002, −0.1 → −0.05); no previous error
    out = pid.step(np.array([0.01, 0.0, -1.0]), v_sc, np.array([0.0, 0.02, 0.0]), dt)
    np.testing.assert_allclose(out, [0.1 + 0.02 + 0.001, -0.04 - 0.002, -2.0 - 0.05], rtol=1e-12)
    # tick 2: e = (0.015, −0.01, −1), ė = (0.5, 1.0, 0) m/s; ∫ = (0.0025, −0.003, −0.05)
    out = pid.step(np.array([0.025, 0.0, -1.0]), v_sc, np.array([0.01, 0.01, 0.0]), dt)
    np.testing.assert_allclose(
        out, [0.1 + 0.03 + 0.0025 + 0.25, -0.02 - 0.003 + 0.5, -2.0 - 0.05 + 0.0], rtol=1e-12
    )
    pid.reset()  # no D kick from the error before a reset
    out = pid.step(np.array([0.025, 0.0, -1.0]), v_sc, np.array([0.01, 0.01, 0.0]), dt)
    np.testing.assert_allclose(out, [0.1 + 0.03 + 0.0015, -0.02 - 0.001, -2.0 - 0.05], rtol=1e-12)


def test_limits():
    assert np.allclose(limit_step(np.zeros(3), np.array([1.0, 0, 0]), 0.25, 0.01), [0.0025, 0, 0])
    assert np.allclose(limit_step(np.zeros(3), np.array([0.001, 0, 0]), 0.25, 0.01), [0.001, 0, 0])
    assert np.allclose(clip_to_box(np.array([2.0, -2.0, 0.5]), [0, 0, 0], [1, 1, 1]), [1, 0, 0.5])


def test_clip_is_np_clip_up_to_the_sign_of_zero() -> None:
    from common.numerics import clip

    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 3))
    x[::17] = np.nan
    lo, hi = np.array([-0.5, 0.0, -1.0]), np.array([0.5, 0.2, 1.0])
    np.testing.assert_array_equal(clip(x, lo, hi), np.clip(x, lo, hi))  # NaN stays NaN in both
    assert clip(np.float64(2.0), 0.0, 1.0) == 1.0
    z = clip(np.array([-0.0]), 0.0, 1.0)
    assert z[0] == 0.0 and not np.signbit(z[0]) and np.signbit(np.clip(np.array([-0.0]), 0.0, 1.0)[0])


def test_vector_norm_is_np_linalg_norm_to_an_ulp() -> None:
    from common.numerics import vector_norm

    rng = np.random.default_rng(1)
    V = rng.normal(size=(2000, 3)) * rng.lognormal(sigma=3.0, size=(2000, 1))
    got = np.array([vector_norm(v) for v in V])
    np.testing.assert_allclose(got, np.linalg.norm(V, axis=1), rtol=4e-16, atol=0.0)
    assert vector_norm(np.zeros(3)) == 0.0
    assert vector_norm(np.array([3.0, 4.0, 12.0])) == 13.0
    assert vector_norm(np.array([np.inf, 0.0, 0.0])) == np.inf
    assert np.isnan(vector_norm(np.array([np.nan, 1.0, 0.0])))
