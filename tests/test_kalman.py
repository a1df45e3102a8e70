"""Tests of common/kalman.py: the paper's KF presets, the pure predict/update, and multi-operator fusion.

Float64-aware: with P0 = 1e15 the position variance after an update is ~1e-21 of the prior, so exact
comparisons are only made where the arithmetic is exact, and tolerances elsewhere are stated.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from filterpy.kalman import update as fp_update

from common.kalman import (
    PAPER_W_PRINTED,
    FusionKalman,
    KalmanPreset,
    consistent_preset,
    make_preset,
    nearest_psd,
    paper_preset,
    predict,
    update_scalar,
)

CONTROL_DT_S = 0.01  # 100 Hz, §III-B


def _min_eig(M: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(M).min())


# --- presets -------------------------------------------------------------------------------------------


def test_paper_preset_verbatim() -> None:
    p = paper_preset()
    assert p.name == "paper"
    assert p.model_dt_s == 1e-3
    np.testing.assert_array_equal(p.A, [[1.0, 1e-3, 1e-6 / 2], [0.0, 1.0, 1e-3], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(p.C, [[1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(p.P0, np.diag([1e15, 1e15, 1e15]))
    assert p.R == 1e-6
    assert p.A.dtype == np.float64 and not p.A.flags.writeable


def test_printed_W_is_indefinite() -> None:
    W = PAPER_W_PRINTED
    np.testing.assert_array_equal(W[2, 2], 1e-4 / 2)
    minor = W[1, 1] * W[2, 2] - W[1, 2] ** 2  # 1e-8/4 · 1e-4/2 − (1e-6/2)² = 1.25e-13 − 2.5e-13
    assert minor == pytest.approx(-1.25e-13, rel=1e-12)
    assert np.linalg.det(W[1:, 1:]) == pytest.approx(-1.25e-13, rel=1e-9)
    assert _min_eig(W) < -1e-9  # ≈ −2.5e-9: far beyond round-off for entries up to 5e-5
    with pytest.raises(ValueError, match="positive semi-definite"):
        KalmanPreset("paper", paper_preset().A, W, np.array([[1.0, 0, 0]]), np.eye(3), 1e-6, 1e-3)


def test_projected_W_is_psd_and_close_to_printed() -> None:
    Wp = paper_preset().W
    np.testing.assert_array_equal(Wp, Wp.T)
    # eigenvalue 0 is reconstructed with round-off ~ eps·‖W‖ ≈ 1e-20
    assert _min_eig(Wp) >= -1e-18
    dist = np.linalg.norm(Wp - PAPER_W_PRINTED, "fro")
    # Higham: the distance is the norm of the clipped negative eigenvalues, here one of ≈ 2.4998e-9
    lam = np.linalg.eigvalsh(PAPER_W_PRINTED)
    assert dist == pytest.approx(np.linalg.norm(lam[lam < 0]), rel=1e-6)
    assert dist == pytest.approx(2.4998e-9, rel=1e-4)
    assert dist / np.linalg.norm(PAPER_W_PRINTED, "fro") < 1e-4
    # nearer than another PSD candidate (the jerk model, which differs in one entry by 5e-5)
    assert dist < np.linalg.norm(consistent_preset(CONTROL_DT_S).W - PAPER_W_PRINTED, "fro")


def test_nearest_psd_properties() -> None:
    psd = np.array([[2.0, 1.0], [1.0, 2.0]])
    np.testing.assert_allclose(nearest_psd(psd), psd, rtol=0, atol=1e-15)
    # symmetric part of a non-symmetric input, then clipped: diag(1, −1) → diag(1, 0)
    out = nearest_psd(np.array([[1.0, 3.0], [-3.0, -1.0]]))
    np.testing.assert_allclose(out, [[1.0, 0.0], [0.0, 0.0]], atol=1e-15)
    with pytest.raises(ValueError):
        nearest_psd(np.zeros((2, 3)))


def test_consistent_preset_is_printed_W_except_last_entry() -> None:
    p = consistent_preset(CONTROL_DT_S)
    assert p.name == "consistent" and p.model_dt_s == CONTROL_DT_S
    np.testing.assert_allclose(p.A, [[1.0, 0.01, 0.5e-4], [0.0, 1.0, 0.01], [0.0, 0.0, 1.0]], rtol=1e-15)
    expected = PAPER_W_PRINTED.copy()
    expected[2, 2] = 1e-4  # dt² where the paper prints 1e-4/2
    np.testing.assert_allclose(p.W, expected, rtol=1e-12, atol=0)
    assert _min_eig(p.W) >= -1e-18
    assert p.R == 1e-6
    np.testing.assert_array_equal(p.P0, 1e15 * np.eye(3))
    q = consistent_preset(0.001, jerk_var=4.0, R=1e-4, P0_scale=1.0)
    np.testing.assert_allclose(q.W[2, 2], 4.0 * 1e-6, rtol=1e-12)
    assert q.R == 1e-4 and q.P0[0, 0] == 1.0


def test_make_preset() -> None:
    assert make_preset("paper", CONTROL_DT_S).name == "paper"
    c = make_preset("consistent", 0.001)
    assert c.name == "consistent" and c.model_dt_s == 0.001
    with pytest.raises(ValueError, match="unknown Kalman preset"):
        make_preset("exact", CONTROL_DT_S)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"A": np.eye(2)},
        {"C": np.array([1.0, 0.0, 0.0])},
        {"R": 0.0},
        {"R": float("nan")},
        {"model_dt_s": -1.0},
        {"P0": -np.eye(3)},
    ],
)
def test_preset_rejects_bad_input(kwargs: dict) -> None:
    base = dict(
        name="x",
        A=np.eye(3),
        W=np.zeros((3, 3)),
        C=np.array([[1.0, 0, 0]]),
        P0=np.eye(3),
        R=1.0,
        model_dt_s=1.0,
    )
    base.update(kwargs)
    with pytest.raises(ValueError):
        KalmanPreset(**base)


# --- pure predict / update -----------------------------------------------------------------------------


def test_predict_update_two_steps_by_hand() -> None:
    """dt = 1, W = diag(1/4, 0, 1), P0 = I, R = 1, x0 = 0, observations z = 1 then 2."""
    A = np.array([[1.0, 1.0, 0.5], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    W = np.diag([0.25, 0.0, 1.0])
    C = np.array([[1.0, 0.0, 0.0]])
    R = 1.0
    x, P = np.zeros(3), np.eye(3)

    # step 1, predict: x = A·0 = 0; P = A·I·Aᵀ + W, rows of A a0=[1,1,½], a1=[0,1,1], a2=[0,0,1]:
    # a0·a0 = 1+1+¼ = 9/4 (+¼) = 5/2, a0·a1 = 1+½ = 3/2, a0·a2 = ½, a1·a1 = 2, a1·a2 = 1, a2·a2 = 1 (+1) = 2
    x, P = predict(x, P, A, W)
    np.testing.assert_allclose(x, [0, 0, 0])
    np.testing.assert_allclose(P, [[5 / 2, 3 / 2, 1 / 2], [3 / 2, 2, 1], [1 / 2, 1, 2]], rtol=1e-15)
    # step 1, update z = 1: S = 5/2 + 1 = 7/2; K = P[:,0]/S = [5/7, 3/7, 1/7]; y = 1 − 0 = 1; x = K
    # P = P − K S Kᵀ = P − P[:,0] P[0,:]/S: 5/2 − 25/14 = 5/7, 3/2 − 15/14 = 3/7, 1/2 − 5/14 = 1/7,
    # 2 − 9/14 = 19/14, 1 − 3/14 = 11/14, 2 − 1/14 = 27/14
    x, P = update_scalar(x, P, 1.0, C, R)
    np.testing.assert_allclose(x, [5 / 7, 3 / 7, 1 / 7], rtol=1e-15)
    P1 = np.array([[5 / 7, 3 / 7, 1 / 7], [3 / 7, 19 / 14, 11 / 14], [1 / 7, 11 / 14, 27 / 14]])
    np.testing.assert_allclose(P, P1, rtol=1e-14)

    # step 2, predict: x = A x = [5/7 + 3/7 + ½·1/7, 3/7 + 1/7, 1/7] = [17/14, 4/7, 1/7]
    # A P: row0 = [17/14, 61/28, 53/28], row1 = [4/7, 15/7, 19/7], row2 = [1/7, 11/14, 27/14]
    # (A P) Aᵀ + W: (0,0) = 17/14 + 61/28 + ½·53/28 = 243/56 (+¼) = 257/56, (0,1) = 61/28 + 53/28 = 57/14,
    # (0,2) = 53/28, (1,1) = 15/7 + 19/7 = 34/7, (1,2) = 19/7, (2,2) = 27/14 (+1) = 41/14
    x, P = predict(x, P, A, W)
    np.testing.assert_allclose(x, [17 / 14, 4 / 7, 1 / 7], rtol=1e-15)
    P2 = np.array([[257 / 56, 57 / 14, 53 / 28], [57 / 14, 34 / 7, 19 / 7], [53 / 28, 19 / 7, 41 / 14]])
    np.testing.assert_allclose(P, P2, rtol=1e-14)
    # step 2, update z = 2: S = 257/56 + 1 = 313/56; K = [257/56, 57/14, 53/28]·56/313 = [257, 228, 106]/313
    # y = 2 − 17/14 = 11/14; x0 = 17/14 + 257/313·11/14 = 582/313, x1 = 4/7 + 228/313·11/14 = 358/313,
    # x2 = 1/7 + 106/313·11/14 = 128/313; P = P − P[:,0] P[0,:]/S → [[257, 228, 106], [228, 592, 418],
    # [106, 418, 716]]/313
    x, P = update_scalar(x, P, 2.0, C, R)
    np.testing.assert_allclose(x, np.array([582, 358, 128]) / 313, rtol=1e-14)
    P3 = np.array([[257, 228, 106], [228, 592, 418], [106, 418, 716]]) / 313
    np.testing.assert_allclose(P, P3, rtol=1e-13)


def test_predict_update_are_pure() -> None:
    p = consistent_preset(CONTROL_DT_S, P0_scale=1.0)
    x0, P0 = np.array([1.0, 2.0, 3.0]), np.array(p.P0)
    x, P = predict(x0, P0, p.A, p.W)
    update_scalar(x, P, 0.5, p.C, p.R)
    np.testing.assert_array_equal(x0, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(P0, np.eye(3))
    with pytest.raises(ValueError):
        update_scalar(x, P, 0.5, p.C, 0.0)
    with pytest.raises(ValueError):
        update_scalar(x, P, float("nan"), p.C, p.R)


def test_one_step_with_P0_1e15() -> None:
    """First update of the paper preset: x ≈ z, P finite, symmetric, PSD, position variance = R."""
    p = paper_preset()
    z = 0.55
    x, P = predict(np.zeros(3), p.P0, p.A, p.W)
    x, P = update_scalar(x, P, z, p.C, p.R)
    assert x[0] == pytest.approx(z, rel=1e-12)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    np.testing.assert_allclose(P, P.T, rtol=1e-15, atol=0)
    assert _min_eig(P) >= -1e-9 * np.abs(P).max()
    # Joseph form keeps the position variance (K₀ rounds to exactly 1, so (I − K C) has a zero first row
    # and P₀₀ = K₀ R K₀ = R); the short form P − K C P would give exactly 0 here.
    assert P[0, 0] == pytest.approx(p.R, rel=1e-9)
    xp, Pp = predict(np.zeros(3), p.P0, p.A, p.W)
    K = Pp[:, 0] / (Pp[0, 0] + p.R)
    assert (Pp - np.outer(K, Pp[0, :]))[0, 0] == 0.0


def test_stacked_rows_singular_sequential_finite() -> None:
    p = paper_preset()
    z = 0.05
    x, P = predict(np.zeros(3), p.P0, p.A, p.W)
    H2 = np.vstack([p.C, p.C])
    S = H2 @ P @ H2.T + p.R * np.eye(2)
    assert S[0, 0] == S[0, 1]  # p + R == p in float64: the two rows are indistinguishable
    assert np.linalg.cond(S) > 1e15
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.inv(S)
    # filterpy's procedural update swallows the LinAlgError and falls back to an element-wise 1/S:
    xb, _ = fp_update(x, P, np.array([z, z]), p.R * np.eye(2), H2)
    assert not np.isclose(xb[0], z, rtol=1e-3)
    # sequential scalar updates of the same two rows are finite and right
    xs, Ps = update_scalar(x, P, z, p.C, p.R)
    xs, Ps = update_scalar(xs, Ps, z, p.C, p.R)
    assert np.all(np.isfinite(xs)) and np.all(np.isfinite(Ps))
    assert xs[0] == pytest.approx(z, rel=1e-12)
    assert Ps[0, 0] == pytest.approx(p.R / 2, rel=1e-9)


@pytest.mark.parametrize(("P0_scale", "n_steps"), [(1.0, 30), (1e6, 30), (1e15, 2)])
def test_two_identical_observations_equal_one_with_half_R(P0_scale: float, n_steps: int) -> None:
    """With P0 = 1e15 only the first 2 steps are compared: from step 3 both runs carry the float64
    transient of test_P0_1e15_float64_transient, with different round-off."""
    p = consistent_preset(CONTROL_DT_S, P0_scale=P0_scale)
    rng = np.random.default_rng(7)
    xa = xb = np.zeros(3)
    Pa = Pb = np.array(p.P0)
    for z in 0.1 + 1e-3 * rng.standard_normal(n_steps):
        xa, Pa = predict(xa, Pa, p.A, p.W)
        xa, Pa = update_scalar(xa, Pa, z, p.C, p.R)
        xa, Pa = update_scalar(xa, Pa, z, p.C, p.R)
        xb, Pb = predict(xb, Pb, p.A, p.W)
        xb, Pb = update_scalar(xb, Pb, z, p.C, p.R / 2)
    # round-off of P0 ≈ eps·P0_scale enters the velocity/acceleration variances, hence not 1e-15
    np.testing.assert_allclose(xa, xb, rtol=1e-7, atol=1e-15)
    np.testing.assert_allclose(Pa, Pb, rtol=1e-6, atol=1e-20)


def _exact_fusion(preset: KalmanPreset, zs: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The same filter in exact rational arithmetic (short form is exact here), one axis."""
    A = [[Fraction(v) for v in row] for row in preset.A]
    W = [[Fraction(v) for v in row] for row in preset.W]
    P = [[Fraction(v) for v in row] for row in preset.P0]
    R = Fraction(preset.R)
    x = [Fraction(0)] * 3
    out = []
    for z_row in zs:
        x = [sum(A[i][k] * x[k] for k in range(3)) for i in range(3)]
        AP = [[sum(A[i][k] * P[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
        P = [[sum(AP[i][k] * A[j][k] for k in range(3)) + W[i][j] for j in range(3)] for i in range(3)]
        for z in z_row:
            S = P[0][0] + R
            K = [P[i][0] / S for i in range(3)]
            y = Fraction(float(z)) - x[0]
            x = [x[i] + K[i] * y for i in range(3)]
            P = [[P[i][j] - K[i] * P[0][j] for j in range(3)] for i in range(3)]
        out.append((np.array([float(v) for v in x]), np.array([[float(v) for v in row] for row in P])))
    return out


def test_P0_1e15_float64_transient() -> None:
    """P0 = 1e15: for a few steps float64 cannot hold the velocity/acceleration variances.

    consistent preset: P indefinite on steps 2–4 while the exact P is positive definite, then PSD again;
    paper preset (1 ms model step, larger model-unit variances): PSD throughout, close to exact.
    """
    n = 10
    rng = np.random.default_rng(11)
    zs = 0.1 + 0.05 * CONTROL_DT_S * np.arange(1, n + 1)[:, None] + 1e-4 * rng.standard_normal((n, 2))
    for name in ("consistent", "paper"):
        p = make_preset(name, CONTROL_DT_S)
        exact = _exact_fusion(p, zs)
        kf = FusionKalman(p, 2, CONTROL_DT_S, n_axes=1, backend="filterpy")
        min_eig = []
        for i in range(n):
            kf.step(zs[i][:, None])
            assert _min_eig(exact[i][1]) > 0.0
            min_eig.append(_min_eig(kf.P[0]))
            assert np.all(np.isfinite(kf.P))
        if name == "consistent":
            assert min(min_eig[1:4]) < -1.0
            assert min(min_eig[4:]) > 0.0
        else:
            assert min(min_eig) > 0.0
            np.testing.assert_allclose(kf.state_model[0], exact[-1][0], rtol=0.05)


def test_P0_1e15_transient_decays() -> None:
    """The float64 damage of P0 = 1e15 is a transient: by 3 s the consistent preset agrees with a
    well-conditioned P0 = 1e6 run (whose prior is as uninformative on a metre scale)."""
    n = 300
    rng = np.random.default_rng(7)
    t = CONTROL_DT_S * np.arange(1, n + 1)
    zs = 0.1 + 0.05 * t[:, None] + 1e-3 * rng.standard_normal((n, 2))
    big = FusionKalman(consistent_preset(CONTROL_DT_S, P0_scale=1e15), 2, CONTROL_DT_S, n_axes=1)
    ref = FusionKalman(consistent_preset(CONTROL_DT_S, P0_scale=1e6), 2, CONTROL_DT_S, n_axes=1)
    dv = []
    for i in range(n):
        dv.append(abs(big.step(zs[i][:, None])[0, 1] - ref.step(zs[i][:, None])[0, 1]))
    assert dv[9] > 1e-4  # m/s, at 0.1 s
    assert dv[99] < 1e-3  # at 1 s
    assert dv[-1] < 1e-8  # at 3 s
    np.testing.assert_allclose(big.state_si[0, 0], ref.state_si[0, 0], atol=1e-10)


# --- FusionKalman --------------------------------------------------------------------------------------


def _circle_run(preset_name: str, seed: int = 0) -> dict[str, float]:
    """0.1 m / 10 s circle at 100 Hz, 2 operators each adding 8–12 Hz tremor of amplitude 1e-4 m per axis."""
    n = 1000
    t = np.arange(1, n + 1) * CONTROL_DT_S
    r_m, w = 0.1, 2 * np.pi / 10.0
    centre = np.array([0.55, 0.0, 0.198])
    pos = np.stack(
        [centre[0] + r_m * np.cos(w * t), centre[1] + r_m * np.sin(w * t), np.full(n, centre[2])], axis=1
    )
    vel = np.stack([-r_m * w * np.sin(w * t), r_m * w * np.cos(w * t), np.zeros(n)], 1)
    rng = np.random.default_rng(seed)
    ops = []
    for _ in range(2):
        f_hz = rng.uniform(8.0, 12.0, size=3)
        phase = rng.uniform(0.0, 2 * np.pi, size=3)
        ops.append(pos + 1e-4 * np.sin(2 * np.pi * f_hz * t[:, None] + phase))
    kf = FusionKalman(make_preset(preset_name, CONTROL_DT_S), n_obs=2, control_dt_s=CONTROL_DT_S)
    est = np.array([kf.step(np.stack([ops[0][i], ops[1][i]])) for i in range(n)])
    m = t >= 1.0
    pos_err = est[m, :, 0] - pos[m]
    vel_rel = np.linalg.norm(est[m, :, 1] - vel[m], axis=1) / np.linalg.norm(vel[m], axis=1)
    return {
        "rmse_m": float(np.sqrt(np.mean(np.sum(pos_err**2, axis=1)))),
        "vel_rel_max": float(vel_rel.max()),
        "acc_ratio": float(np.mean(np.linalg.norm(est[m, :2, 2], axis=1)) / (r_m * w**2)),
    }


def test_fusion_tracks_circle_consistent() -> None:
    res = _circle_run("consistent")
    # The 2 mm / 10 % with room only for noise: measured 0.034 mm and 1.4 % (seeded, deterministic)
    assert res["rmse_m"] < 1e-4
    assert res["vel_rel_max"] < 0.03  # at every step after 1 s
    assert res["acc_ratio"] == pytest.approx(1.0, abs=0.05)


def test_fusion_tracks_circle_paper() -> None:
    """The paper preset does not meet 2 mm / 10 %: measured ≈ 2.3 mm RMSE and up to ≈ 19 % velocity error.

    Its effective SI process noise D W Dᵀ (D = diag(1, 0.1, 0.01)) has velocity and acceleration noise
    100× and 20000× below the jerk model's, so it treats the circle's turning acceleration as nearly
    constant: a steady lag, the speed ≈ 15 % high, 1.3 mm radial overshoot. The SI rescaling itself is
    right (the mean acceleration magnitude matches ω² r).
    """
    res = _circle_run("paper")
    assert 2e-3 < res["rmse_m"] < 3e-3  # misses 2 mm (measured 2.29 mm)
    assert 0.10 < res["vel_rel_max"] < 0.25  # misses 10 % (measured 18.6 %)
    assert res["acc_ratio"] == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("preset_name", ["paper", "consistent"])
@pytest.mark.parametrize("order", [1, 2])
def test_si_rescaling_on_polynomial(preset_name: str, order: int) -> None:
    """A constant-acceleration filter follows a ramp / parabola with no steady-state error, in SI units."""
    kf = FusionKalman(make_preset(preset_name, CONTROL_DT_S), n_obs=1, control_dt_s=CONTROL_DT_S, n_axes=1)
    v_m_s, a_m_s2 = 0.05, 0.02
    for i in range(1, 3001):
        t = i * CONTROL_DT_S
        z = 0.3 + v_m_s * t + (0.5 * a_m_s2 * t**2 if order == 2 else 0.0)
        state = kf.step(np.array([[z]]))
    assert state[0, 0] == pytest.approx(z, abs=1e-7)
    assert state[0, 1] == pytest.approx(v_m_s + (a_m_s2 * t if order == 2 else 0.0), rel=1e-4)
    assert state[0, 2] == pytest.approx(a_m_s2 if order == 2 else 0.0, abs=1e-4)
    s = kf.time_scale
    np.testing.assert_allclose(kf.state_si, kf.state_model * [1.0, s, s**2])
    np.testing.assert_allclose(kf.P_si[0], kf.P[0] * np.outer([1, s, s**2], [1, s, s**2]))


def test_time_scale() -> None:
    assert FusionKalman(paper_preset(), 1, 0.01).time_scale == pytest.approx(0.1)
    assert FusionKalman(paper_preset(), 1, 0.001).time_scale == pytest.approx(1.0)
    assert FusionKalman(consistent_preset(0.01), 1, 0.01).time_scale == 1.0


@pytest.mark.parametrize("preset_name", ["paper", "consistent"])
def test_fusion_matches_filterpy_kalmanfilter(preset_name: str) -> None:
    """The filterpy backend is filterpy itself, call for call."""
    p = make_preset(preset_name, CONTROL_DT_S)
    n_axes, n_obs = 3, 2
    fk = FusionKalman(p, n_obs, CONTROL_DT_S, n_axes, backend="filterpy")
    kfs = []
    for _ in range(n_axes):
        kf = KalmanFilter(dim_x=3, dim_z=1)
        kf.F, kf.Q, kf.H, kf.P = np.array(p.A), np.array(p.W), np.array(p.C), np.array(p.P0)
        kf.R = np.array([[p.R]])
        kfs.append(kf)
    rng = np.random.default_rng(3)
    for i in range(60):
        z = 0.2 + 0.01 * i + 1e-3 * rng.standard_normal((n_obs, n_axes))
        fk.step(z)
        for k, kf in enumerate(kfs):
            kf.predict()
            for j in range(n_obs):
                kf.update(z[j, k])
    np.testing.assert_allclose(fk.state_model, np.array([kf.x[:, 0] for kf in kfs]), rtol=1e-12, atol=1e-15)
    for k, kf in enumerate(kfs):
        np.testing.assert_allclose(fk.P[k], kf.P, rtol=1e-10, atol=1e-22)


def test_nan_observations_skipped() -> None:
    p = consistent_preset(CONTROL_DT_S)
    two = FusionKalman(p, 2, CONTROL_DT_S)
    one = FusionKalman(p, 1, CONTROL_DT_S)
    rng = np.random.default_rng(5)
    for _ in range(20):
        z = 0.4 + 1e-3 * rng.standard_normal(3)
        out2 = two.step(np.stack([np.full(3, np.nan), z]))
        out1 = one.step(z[None, :])
        assert np.all(np.isfinite(out2))
    np.testing.assert_array_equal(out2, out1)
    np.testing.assert_array_equal(two.P, one.P)
    # an all-NaN step is a pure prediction
    x_before = two.state_model.copy()
    two.step(np.full((2, 3), np.nan))
    np.testing.assert_allclose(two.state_model, x_before @ p.A.T, rtol=1e-15)
    # a NaN on one axis leaves the other axes' updates alone
    a = FusionKalman(p, 1, CONTROL_DT_S)
    b = FusionKalman(p, 1, CONTROL_DT_S)
    a.step(np.array([[0.1, 0.2, np.nan]]))
    b.step(np.array([[0.1, 0.2, 0.3]]))
    np.testing.assert_array_equal(a.state_model[:2], b.state_model[:2])
    assert a.state_model[2, 0] == 0.0 and b.state_model[2, 0] == pytest.approx(0.3)


def test_fusion_rejects_bad_input_and_resets() -> None:
    kf = FusionKalman(paper_preset(), 2, CONTROL_DT_S)
    with pytest.raises(ValueError, match="shape"):
        kf.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        kf.step(np.array([[0.0, 0.0, np.inf], [0.0, 0.0, 0.0]]))
    for bad in ({"n_obs": 0}, {"n_axes": 0}, {"control_dt_s": 0.0}):
        args = {"preset": paper_preset(), "n_obs": 1, "control_dt_s": CONTROL_DT_S} | bad
        with pytest.raises(ValueError):
            FusionKalman(**args)
    kf.step(np.full((2, 3), 0.5))
    assert kf.state_si.shape == (3, 3) and kf.P.shape == (3, 3, 3)
    assert kf.state_si[0, 0] == pytest.approx(0.5)
    kf.reset()
    np.testing.assert_array_equal(kf.state_si, np.zeros((3, 3)))
    np.testing.assert_array_equal(kf.P, np.broadcast_to(paper_preset().P0, (3, 3, 3)))


@pytest.mark.parametrize(
    "preset, rtol, atol",
    [
        (consistent_preset(CONTROL_DT_S, P0_scale=1e6), 1e-10, 1e-12),  # well-conditioned: equal to round-off
        # P0 = 1e15: the first steps' variances are differences of ~1e15 numbers, so the order of the float
        # operations (BLAS in filterpy, Python floats in our shared-covariance path) shows at ~1e-6 relative
        # until the transient dies out; test_numpy_backend_as_close_to_exact_as_filterpy bounds it.
        (paper_preset(), 1e-5, 1e-7),
    ],
)
@pytest.mark.parametrize("mixed_rows", [False, True])
def test_numpy_backend_equals_filterpy(preset, rtol, atol, mixed_rows) -> None:
    """The fast backend (shared covariance in Python floats while every row is all-present or all-missing,
    stacked numpy per-axis covariances after a row is missing on some axes only) gives filterpy's numbers."""
    n_axes, n_obs = 3, 2
    fast = FusionKalman(preset, n_obs, CONTROL_DT_S, n_axes, backend="numpy")
    ref = FusionKalman(preset, n_obs, CONTROL_DT_S, n_axes, backend="filterpy")
    rng = np.random.default_rng(9)
    for i in range(300):
        z = 0.2 + 0.05 * np.sin(0.03 * i) + 1e-4 * rng.standard_normal((n_obs, n_axes))
        if i % 7 == 3:
            if mixed_rows:
                z[0, 1] = np.nan  # one operator missing on one axis: leaves the shared path
            else:
                z[0] = np.nan  # one operator missing on every axis
        if i % 11 == 5:
            z[:] = np.nan  # a pure prediction
        np.testing.assert_allclose(fast.step(z), ref.step(z), rtol=rtol, atol=atol)
    assert (fast._P_shared is None) == mixed_rows
    np.testing.assert_allclose(fast.P, ref.P, rtol=1e-6, atol=1e-18)


def test_numpy_backend_as_close_to_exact_as_filterpy() -> None:
    """paper preset, P0 = 1e15: over the round-off transient the fast backend stays as close to the
    exact-arithmetic filter as filterpy itself does."""
    n = 10
    rng = np.random.default_rng(5)
    zs = 0.1 + 0.05 * CONTROL_DT_S * np.arange(1, n + 1)[:, None] + 1e-4 * rng.standard_normal((n, 2))
    p = paper_preset()
    exact = _exact_fusion(p, zs)
    fast = FusionKalman(p, 2, CONTROL_DT_S, n_axes=1, backend="numpy")
    ref = FusionKalman(p, 2, CONTROL_DT_S, n_axes=1, backend="filterpy")
    for i in range(n):
        fast.step(zs[i][:, None])
        ref.step(zs[i][:, None])
        err_fast = np.abs(fast.state_model[0] - exact[i][0])
        err_ref = np.abs(ref.state_model[0] - exact[i][0])
        assert np.all(err_fast <= 1.05 * err_ref + 1e-12)


def test_numpy_backend_converges_to_filterpy_with_P0_1e15() -> None:
    """consistent preset, P0 = 1e15: the first steps are float64 round-off in both (see the transient test);
    after it has died out the two backends agree."""
    p = consistent_preset(CONTROL_DT_S)
    fast = FusionKalman(p, 2, CONTROL_DT_S, backend="numpy")
    ref = FusionKalman(p, 2, CONTROL_DT_S, backend="filterpy")
    rng = np.random.default_rng(4)
    for i in range(400):
        z = 0.3 + 0.02 * np.sin(0.05 * i) + 1e-4 * rng.standard_normal((2, 3))
        a, b = fast.step(z), ref.step(z)
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize(
    ("preset_name", "n_obs", "reaches_fixed_point"),
    # the consistent preset's P keeps moving by ~1e-22 for ever: it never takes the shortcut
    [("paper", 2, True), ("paper", 1, True), ("consistent", 2, False)],
)
def test_fixed_point_shortcut_is_bit_for_bit_the_full_update(
    preset_name: str, n_obs: int, reaches_fixed_point: bool
) -> None:
    """Once P is at its fixed point the shared path reuses P and the gains; a filter that always updates
    P in full gives the very same states and covariances, also across released rows, a row missing on one
    axis only, pure predictions and a reset in the middle of a steady stretch."""
    dt = 0.001
    fast = FusionKalman(make_preset(preset_name, dt), n_obs, dt)
    full = FusionKalman(make_preset(preset_name, dt), n_obs, dt)
    rng = np.random.default_rng(2)
    # each event comes > 2 s after the one before, once the paper preset's P is at its fixed point again
    release, predict, reset, one_axis = 2600, 5000, 7500, 10000
    shortcut_steps, steady_before = 0, []
    for k in range(12000):
        z = 0.3 + 0.01 * rng.standard_normal((n_obs, 3))
        if k in (release, predict, reset, one_axis):
            steady_before.append(fast._steady is not None)
        if n_obs > 1 and k in (release, release + 1):
            z[1] = np.nan  # a released operator: another pattern moves P off its fixed point
        if k == predict:
            z[:] = np.nan  # a pure prediction
        if k == one_axis:
            z[0, 1] = np.nan  # one axis of one row missing: the axes no longer share P
        if k == reset:
            fast.reset()
            full.reset()
        full._steady = None
        shortcut_steps += fast._steady is not None
        assert np.array_equal(fast.step(z), full.step(z)), k
        assert np.array_equal(fast.P, full.P), k
    if reaches_fixed_point:  # the paper preset reaches its fixed point in ~2 s at 1 kHz
        assert shortcut_steps > 1000 and all(steady_before), steady_before
    else:
        assert shortcut_steps == 0
