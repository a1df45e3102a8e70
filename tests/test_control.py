"""Slave control maths: restoration, Eq. 13 blend, PID and limits."""

import numpy as np
import pytest

from common.control import (
    CartesianPid,
    FixedArbitration,
    LinearExtrapolation,
    NoRestoration,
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
