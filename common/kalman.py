"""Kalman filter of the paper's §II-A (Eq. 1–6, Remark 1): N operators' commands → one fused state.

Per Cartesian axis the state is constant-acceleration, X = [x, ẋ, ẍ] (Eq. 1), observed through
C = [1, 0, 0] (Eq. 2). Each operator contributes one observation row; the rows are applied one at a time
as scalar updates (DESIGN.md §2–§3). The maths is filterpy's (`filterpy.kalman.predict` / `update`); this
module only fixes the paper's parameters, the fusion loop and the units.

Equation mapping. The paper writes the filter in one-step-predictor form: Eq. 3 X*_i = A X̂_{i−1},
Eq. 4 X̂_i = X*_i + K_i (Z_i − C X*_i), Eq. 5 K_i = P_{i−1} Cᵀ (C P_{i−1} Cᵀ + R)⁻¹ and
Eq. 6 P_i = A (P_{i−1} − K_i C P_{i−1}) Aᵀ + W, so its P_{i−1} is the prior covariance of X*_i. We run the
usual predict-then-update cycle: `predict` is Eq. 3 plus the "A(·)Aᵀ + W" half of Eq. 6, `update_scalar`
is Eq. 4–5 plus the "P − K C P" half of Eq. 6. The sequence of operations is the same; only P0 is read as
the covariance of X̂_0 (filterpy's convention) rather than of X*_1, which with P0 = 1e15·I makes no
difference.

Joseph form. filterpy 2.0.0's `update` (procedural and `KalmanFilter.update`) computes
P = (I − K H) P (I − K H)ᵀ + K R Kᵀ (read from its source, `kalman_filter.py`), not P − K H P. With
P0 = 1e15 the gain's first entry rounds to exactly 1, so the short form returns a position variance of 0;
the Joseph form returns exactly R, symmetric and PSD.

P0 = 1e15 in float64. The Joseph form does not save the next few steps: the velocity and acceleration
variances are then differences of ~1e15 numbers (ulp 0.125) whose true values are ~1e-2 … 1e2. With the
`consistent` preset at 100 Hz, P is indefinite on steps 2–4 (smallest eigenvalue ≈ −1e3) and the velocity
is off the exact-arithmetic filter by ~1e-2 m/s at 0.1 s, ~2e-5 m/s at 1 s and ~3e-10 m/s at 3 s; the
transient then dies out. The `paper` preset (1 ms model step, so larger model-unit variances) stays PSD,
≈ 1e-5 m/s off at 1 s. P0_scale = 1e6 is as uninformative on a metre scale and matches exact arithmetic
to ~1e-10 m/s from the start. The default stays the paper's 1e15.

Why sequential scalar updates. With P0 = 1e15 the innovation covariance of two stacked identical rows is
S = [[p + R, p], [p, p + R]] with p ≈ 1e15; in float64 p + R == p, so S is exactly singular
(filterpy's procedural `update` then silently falls back to an element-wise 1/S and returns nonsense).
Scalar updates only ever divide by p + R > 0. For independent observation noise the two are the same
estimator in exact arithmetic.

Units. The `paper` preset's A (§III-B) assumes a 1 ms step while control runs at 100 Hz. We keep the
paper's filter verbatim (one filter step per control step) and rescale its output: with
s = model_dt_s / control_dt_s, ẋ_SI = ẋ_model · s and ẍ_SI = ẍ_model · s². For the `consistent` preset
model_dt_s = control_dt_s and s = 1.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)


@functools.cache
def _filterpy():
    """filterpy's (predict, update), imported on first use: its package import pulls in scipy.stats
    (over a second), and the stations run the numpy path, which never needs it."""
    from filterpy.kalman import predict, update

    return predict, update


def _fp_predict(x, P, F, Q):
    return _filterpy()[0](x, P, F=F, Q=Q)


def _fp_update(x, P, z, R, H):
    return _filterpy()[1](x, P, z, R, H)


DIM_X = 3
"""State size per axis: [x, ẋ, ẍ]."""

PRESET_NAMES = ("paper", "consistent")

PAPER_MODEL_DT_S = 1e-3
"""The step the paper's A (§III-B) assumes: A[0, 1] = 1e-3, A[0, 2] = 1e-6/2 = dt²/2."""

PAPER_W_PRINTED = np.array(
    [
        [1e-12 / 36, 1e-10 / 12, 1e-8 / 6],
        [1e-10 / 12, 1e-8 / 4, 1e-6 / 2],
        [1e-8 / 6, 1e-6 / 2, 1e-4 / 2],
    ]
)
"""W exactly as printed in §III-B. Not PSD: its lower 2×2 minor is 1e-8/4 · 1e-4/2 − (1e-6/2)² = −1.25e-13."""


def _psd_tol(M: np.ndarray) -> float:
    """Round-off allowance for an eigenvalue test on M: a few ulps of its largest eigenvalue."""
    return 64.0 * np.finfo(np.float64).eps * max(float(np.max(np.abs(M))), np.finfo(np.float64).tiny)


def _is_psd(M: np.ndarray) -> bool:
    tol = _psd_tol(M)
    return bool(np.allclose(M, M.T, rtol=0.0, atol=tol) and np.linalg.eigvalsh(M).min() >= -tol)


def _frozen_f64(M: np.ndarray | float, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.array(M, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class KalmanPreset:
    """One axis' filter parameters (paper symbols). Arrays are float64 and read-only.

    `eq=False`: element-wise array comparison has no single truth value; compare fields explicitly.
    """

    name: str
    """"paper" or "consistent"; recorded in every result (DESIGN.md §3)."""
    A: np.ndarray
    """(3, 3) state transition, Eq. 1."""
    W: np.ndarray
    """(3, 3) process noise covariance, Eq. 1; symmetric PSD."""
    C: np.ndarray
    """(1, 3) observation row, Eq. 2; one per operator."""
    P0: np.ndarray
    """(3, 3) initial state covariance."""
    R: float
    """Observation noise variance of one operator's row, Eq. 2 (m², in the position's units)."""
    model_dt_s: float
    """The step A assumes; outputs are rescaled by model_dt_s / control_dt_s (module docstring)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "A", _frozen_f64(self.A, (DIM_X, DIM_X), "A"))
        object.__setattr__(self, "W", _frozen_f64(self.W, (DIM_X, DIM_X), "W"))
        object.__setattr__(self, "C", _frozen_f64(self.C, (1, DIM_X), "C"))
        object.__setattr__(self, "P0", _frozen_f64(self.P0, (DIM_X, DIM_X), "P0"))
        if not _is_psd(self.W):
            lam = np.linalg.eigvalsh(self.W)
            raise ValueError(f"W must be symmetric positive semi-definite, eigenvalues {lam}")
        if not _is_psd(self.P0):
            raise ValueError("P0 must be symmetric positive semi-definite")
        if not (np.isfinite(self.R) and self.R > 0.0):
            raise ValueError(f"R must be a positive finite variance, got {self.R}")
        if not (np.isfinite(self.model_dt_s) and self.model_dt_s > 0.0):
            raise ValueError(f"model_dt_s must be positive, got {self.model_dt_s}")
        object.__setattr__(self, "R", float(self.R))
        object.__setattr__(self, "model_dt_s", float(self.model_dt_s))


def nearest_psd(M: np.ndarray) -> np.ndarray:
    """Nearest symmetric PSD matrix to M in the Frobenius norm (Higham 1988).

    Symmetrise, then clip the negative eigenvalues to 0. Used to make the paper's printed W a valid
    covariance with the least change.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"M must be square, got shape {M.shape}")
    B = 0.5 * (M + M.T)
    lam, V = np.linalg.eigh(B)
    out = (V * np.clip(lam, 0.0, None)) @ V.T
    return 0.5 * (out + out.T)


def constant_acceleration_A(dt_s: float) -> np.ndarray:
    """Eq. 1's A for a constant-acceleration axis over one step of dt_s."""
    return np.array([[1.0, dt_s, 0.5 * dt_s**2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])


def paper_preset() -> KalmanPreset:
    """§III-B verbatim: A (1 ms step), C, P0 = 1e15·I, R = 1e-6; W as printed projected to the nearest PSD.

    The projection moves W by ≈ 2.5e-9 in the Frobenius norm (its one negative eigenvalue). Run at
    100 Hz, its effective SI process noise D W D (D = diag(1, 0.1, 0.01)) has velocity and acceleration
    noise 100× and 2·10⁴× below the jerk model's, so on a 0.1 m / 10 s circle it lags: ≈ 2.3 mm RMSE and
    the speed ≈ 15 % high (tests/test_kalman.py), against ≈ 0.03 mm for the `consistent` preset.
    """
    return KalmanPreset(
        name="paper",
        A=constant_acceleration_A(PAPER_MODEL_DT_S),
        W=nearest_psd(PAPER_W_PRINTED),
        C=np.array([[1.0, 0.0, 0.0]]),
        P0=1e15 * np.eye(DIM_X),
        R=1e-6,
        model_dt_s=PAPER_MODEL_DT_S,
    )


def consistent_preset(
    control_dt_s: float, jerk_var: float = 1.0, R: float = 1e-6, P0_scale: float = 1e15
) -> KalmanPreset:
    """Constant-acceleration model for the configured step, driven by a random jerk.

    A is Eq. 1's for dt = control_dt_s and W = jerk_var · Γ Γᵀ with Γ = [dt³/6, dt²/2, dt]ᵀ (a piecewise
    constant jerk, variance jerk_var, held over each step). For dt = 0.01 and jerk_var = 1 this is exactly
    the paper's printed W except its last entry: Γ Γᵀ[2, 2] = dt² = 1e-4 where the paper prints 1e-4/2,
    and that halved entry is what makes the printed W indefinite (lower 2×2 minor
    1e-8/4 · 1e-4/2 − (1e-6/2)² = −1.25e-13 < 0, whereas Γ Γᵀ is rank one and PSD).
    """
    if not (np.isfinite(control_dt_s) and control_dt_s > 0.0):
        raise ValueError(f"control_dt_s must be positive, got {control_dt_s}")
    if not (np.isfinite(jerk_var) and jerk_var >= 0.0):
        raise ValueError(f"jerk_var must be non-negative, got {jerk_var}")
    if not (np.isfinite(P0_scale) and P0_scale > 0.0):
        raise ValueError(f"P0_scale must be positive, got {P0_scale}")
    dt = float(control_dt_s)
    gamma = np.array([[dt**3 / 6.0], [dt**2 / 2.0], [dt]])
    return KalmanPreset(
        name="consistent",
        A=constant_acceleration_A(dt),
        W=jerk_var * (gamma @ gamma.T),
        C=np.array([[1.0, 0.0, 0.0]]),
        P0=P0_scale * np.eye(DIM_X),
        R=R,
        model_dt_s=dt,
    )


def make_preset(name: str, control_dt_s: float) -> KalmanPreset:
    """The preset a scenario's `[kalman] preset` names, for a control step of control_dt_s."""
    if name == "paper":
        return paper_preset()
    if name == "consistent":
        return consistent_preset(control_dt_s)
    raise ValueError(f"unknown Kalman preset {name!r}; expected one of {PRESET_NAMES}")


def predict(x: np.ndarray, P: np.ndarray, A: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Time update of one axis; pure, float64. Returns new (x, P)."""
    x = np.asarray(x, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    # Eq. 3: X* = A X̂;  Eq. 6 (outer part): P = A P Aᵀ + W
    return _fp_predict(x, P, F=np.asarray(A, dtype=np.float64), Q=np.asarray(W, dtype=np.float64))


def update_scalar(
    x: np.ndarray, P: np.ndarray, z: float, C: np.ndarray, R: float
) -> tuple[np.ndarray, np.ndarray]:
    """Measurement update of one axis with one scalar observation z; pure, float64. Returns new (x, P).

    Joseph form via filterpy: P = (I − K C) P (I − K C)ᵀ + K R Kᵀ.
    """
    x = np.asarray(x, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64).reshape(1, -1)
    if not (np.isfinite(R) and R > 0.0):
        raise ValueError(f"R must be a positive finite variance, got {R}")
    if not np.isfinite(z):
        raise ValueError(f"z must be finite, got {z}")
    # Eq. 5: K = P Cᵀ (C P Cᵀ + R)⁻¹;  Eq. 4: X̂ = X* + K (Z − C X*);  Eq. 6 (inner part): P − K C P (Joseph)
    return _fp_update(x, P, float(z), float(R), C)


def _correct(x: list[list[float]], row: list[float], gains: tuple[float, float, float]) -> None:
    """Eq. 4 in place for every axis: X̂ = X* + K (z − C X*) with C = [1, 0, 0]."""
    k0, k1, k2 = gains
    for v, z in zip(x, row, strict=True):
        e = z - v[0]
        v[0] += k0 * e
        v[1] += k1 * e
        v[2] += k2 * e


@functools.cache
def _note_rescale(model_dt_s: float, control_dt_s: float, time_scale: float) -> None:
    """Say once per process (training builds thousands of filters) that the paper preset is rescaled."""
    logger.info(
        "Kalman preset 'paper' assumes a %.3g s step, control at %.3g s: output rescaled by %.3g",
        model_dt_s,
        control_dt_s,
        time_scale,
    )


class FusionKalman:
    """N operators' position commands → one fused state per axis (one observation row per operator,
    applied as sequential scalar updates; stacking identical rows with P0=1e15 makes S singular in float64).

    Serves the master fusion (n_obs = number of masters, → X_mc), the co-pilot filter (n_obs = number of
    co-pilots, → X_cpf, Ẋ_cpf) and the master-side KF on the received slave state (n_obs = 1, → X̂_s).
    An all-NaN step is a pure prediction.
    """

    def __init__(
        self,
        preset: KalmanPreset,
        n_obs: int,
        control_dt_s: float,
        n_axes: int = 3,
        backend: str = "numpy",
    ) -> None:
        if n_obs < 1:
            raise ValueError(f"n_obs must be at least 1, got {n_obs}")
        if n_axes < 1:
            raise ValueError(f"n_axes must be at least 1, got {n_axes}")
        if not (np.isfinite(control_dt_s) and control_dt_s > 0.0):
            raise ValueError(f"control_dt_s must be positive, got {control_dt_s}")
        if backend not in ("numpy", "filterpy"):
            raise ValueError(f"backend must be 'numpy' or 'filterpy', got {backend!r}")
        self.backend = backend
        """"numpy": all axes at once in stacked arrays (~10x faster); "filterpy": one filterpy call per axis
        and observation, the reference the numpy path is tested against."""
        self.preset = preset
        self.n_obs = int(n_obs)
        self.n_axes = int(n_axes)
        self.control_dt_s = float(control_dt_s)
        self.time_scale = preset.model_dt_s / self.control_dt_s
        """s = model_dt_s / control_dt_s: ẋ_SI = ẋ_model · s, ẍ_SI = ẍ_model · s²."""
        self._si_scale = np.array([1.0, self.time_scale, self.time_scale**2])
        self._A = np.asarray(preset.A, dtype=np.float64)
        self._c = np.asarray(preset.C, dtype=np.float64).reshape(-1)
        self._I = np.eye(DIM_X)
        self._A_rows = self._A.tolist()
        self._W_rows = np.asarray(preset.W, dtype=np.float64).tolist()
        self._shared_ok = backend == "numpy" and np.array_equal(self._c, [1.0, 0.0, 0.0])
        self._all_present = [True] * self.n_obs  # the usual presence pattern, built once, not per step
        if preset.name == "paper" and not np.isclose(self.time_scale, 1.0):
            _note_rescale(preset.model_dt_s, self.control_dt_s, self.time_scale)
        self.reset()

    def reset(self) -> None:
        """Back to X̂ = 0, P = P0 on every axis."""
        self._x = np.zeros((self.n_axes, DIM_X))
        self._P = np.repeat(np.array(self.preset.P0)[None], self.n_axes, axis=0)
        # The axes share A, W, C and R, so while every observation row is present or missing on all axes at
        # once their covariances stay equal: one 3×3 P in Python floats then serves all axes (~5x faster
        # than stacked numpy at this size, where each numpy call costs more than the arithmetic).
        self._P_shared: list[list[float]] | None = self.preset.P0.tolist() if self._shared_ok else None
        # Once a step leaves the shared P bit for bit as it found it, P is at its fixed point for that
        # pattern of present rows (the update is deterministic), and so are the gains: (pattern, gains).
        self._steady: tuple[list[bool], list[tuple[float, float, float] | None]] | None = None
        self._x_rows: list[list[float]] = self._x.tolist()

    def step(self, z_m: np.ndarray) -> np.ndarray:
        """One predict and up to n_obs scalar updates per axis.

        z_m: (n_obs, n_axes) positions in metres; NaN = missing observation (skipped).
        Returns the state in SI units, (n_axes, 3) = [x m, ẋ m/s, ẍ m/s²] per axis.
        """
        z_m = np.asarray(z_m, dtype=np.float64)
        if z_m.shape != (self.n_obs, self.n_axes):
            raise ValueError(f"z_m must have shape {(self.n_obs, self.n_axes)}, got {z_m.shape}")
        rows = z_m.tolist()
        if self._P_shared is not None:
            total = sum(map(sum, rows))
            if total - total == 0.0:  # all finite (a NaN or ±inf makes this NaN): one check on the usual tick
                return self._step_shared(rows, self._all_present)
        if any(z in (math.inf, -math.inf) for row in rows for z in row):
            raise ValueError("z_m must be finite or NaN (missing)")
        p = self.preset
        if self.backend == "numpy" and self._P_shared is not None:
            masks = [[z == z for z in row] for row in rows]  # z == z is False only for NaN
            if all(all(m) or not any(m) for m in masks):
                return self._step_shared(rows, [all(m) for m in masks])
            self._leave_shared()  # an operator missing on some axes only: per-axis covariances from now on
        if self.backend == "filterpy":
            # Same maths as `predict` / `update_scalar`, called on filterpy directly: the inputs are already
            # checked float64, and the wrappers' checks cost ~10 % of a step.
            for k in range(self.n_axes):
                x, P = _fp_predict(self._x[k], self._P[k], F=p.A, Q=p.W)  # Eq. 3, Eq. 6 outer part
                for z in z_m[:, k]:
                    if not np.isnan(z):
                        x, P = _fp_update(x, P, float(z), p.R, p.C)  # Eq. 4–5, Eq. 6 inner part (Joseph)
                self._x[k], self._P[k] = x, P
            return self.state_si
        # All axes at once (they share A, W, C, R): stacked (n_axes, 3) states and (n_axes, 3, 3) covariances.
        A, c = self._A, self._c
        x = self._x @ A.T  # Eq. 3: X* = A X̂
        P = A @ self._P @ A.T + p.W  # Eq. 6, outer part: A P Aᵀ + W
        for z in z_m:  # one scalar observation row per operator, sequentially
            has = ~np.isnan(z)
            if not has.any():
                continue
            PCt = P @ c  # (n_axes, 3)
            S = PCt @ c + p.R  # C P Cᵀ + R, one scalar per axis
            K = PCt / S[:, None]  # Eq. 5
            innov = np.where(has, z - x @ c, 0.0)
            x = x + K * innov[:, None]  # Eq. 4
            IKC = self._I - K[:, :, None] * c[None, None, :]
            P_new = IKC @ P @ IKC.transpose(0, 2, 1) + p.R * (K[:, :, None] * K[:, None, :])  # Joseph form
            P = np.where(has[:, None, None], P_new, P)
        self._x, self._P = x, P
        return self.state_si

    def _step_shared(self, rows: list[list[float]], present: list[bool]) -> np.ndarray:
        """The numpy backend's maths with one covariance for all axes, written out in Python floats for
        C = [1, 0, 0] (the same operations in the same order as the stacked path; ~4x faster at 3x3)."""
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._A_rows
        (w00, w01, w02), (w10, w11, w12), (w20, w21, w22) = self._W_rows
        R = self.preset.R
        # Eq. 3: X* = A X̂, per axis
        x = [
            [a00 * v0 + a01 * v1 + a02 * v2, a10 * v0 + a11 * v1 + a12 * v2, a20 * v0 + a21 * v1 + a22 * v2]
            for v0, v1, v2 in self._x_rows
        ]
        steady = self._steady
        if steady is not None and steady[0] == present:  # P at its fixed point: same P, same gains
            for row, gains in zip(rows, steady[1], strict=True):
                if gains is not None:
                    _correct(x, row, gains)
            return self._set_x(x)
        P_in = self._P_shared
        gains_used: list[tuple[float, float, float] | None] = []
        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = P_in
        # Eq. 6, outer part: P = (A P) Aᵀ + W
        q00, q01, q02 = (
            a00 * p00 + a01 * p10 + a02 * p20,
            a00 * p01 + a01 * p11 + a02 * p21,
            a00 * p02 + a01 * p12 + a02 * p22,
        )
        q10, q11, q12 = (
            a10 * p00 + a11 * p10 + a12 * p20,
            a10 * p01 + a11 * p11 + a12 * p21,
            a10 * p02 + a11 * p12 + a12 * p22,
        )
        q20, q21, q22 = (
            a20 * p00 + a21 * p10 + a22 * p20,
            a20 * p01 + a21 * p11 + a22 * p21,
            a20 * p02 + a21 * p12 + a22 * p22,
        )
        p00, p01, p02 = (
            q00 * a00 + q01 * a01 + q02 * a02 + w00,
            q00 * a10 + q01 * a11 + q02 * a12 + w01,
            q00 * a20 + q01 * a21 + q02 * a22 + w02,
        )
        p10, p11, p12 = (
            q10 * a00 + q11 * a01 + q12 * a02 + w10,
            q10 * a10 + q11 * a11 + q12 * a12 + w11,
            q10 * a20 + q11 * a21 + q12 * a22 + w12,
        )
        p20, p21, p22 = (
            q20 * a00 + q21 * a01 + q22 * a02 + w20,
            q20 * a10 + q21 * a11 + q22 * a12 + w21,
            q20 * a20 + q21 * a21 + q22 * a22 + w22,
        )
        for row, has in zip(rows, present, strict=True):
            if not has:
                gains_used.append(None)
                continue
            S = p00 + R  # C P Cᵀ + R
            k0, k1, k2 = p00 / S, p10 / S, p20 / S  # Eq. 5
            gains_used.append((k0, k1, k2))
            _correct(x, row, (k0, k1, k2))  # Eq. 4
            # Eq. 6, inner part, Joseph form: M = (I − K C) P, then P = M (I − K C)ᵀ + K R Kᵀ
            m = 1.0 - k0
            n00, n01, n02 = m * p00, m * p01, m * p02
            n10, n11, n12 = p10 - k1 * p00, p11 - k1 * p01, p12 - k1 * p02
            n20, n21, n22 = p20 - k2 * p00, p21 - k2 * p01, p22 - k2 * p02
            p00, p01, p02 = (
                n00 * m + R * (k0 * k0),
                n01 - n00 * k1 + R * (k0 * k1),
                n02 - n00 * k2 + R * (k0 * k2),
            )
            p10, p11, p12 = (
                n10 * m + R * (k1 * k0),
                n11 - n10 * k1 + R * (k1 * k1),
                n12 - n10 * k2 + R * (k1 * k2),
            )
            p20, p21, p22 = (
                n20 * m + R * (k2 * k0),
                n21 - n20 * k1 + R * (k2 * k1),
                n22 - n20 * k2 + R * (k2 * k2),
            )
        P_out = [[p00, p01, p02], [p10, p11, p12], [p20, p21, p22]]
        # == on floats is bit equality but for ±0, so a fixed point is only taken without zeros in P
        fixed = P_out == P_in and all(v != 0.0 for r in P_out for v in r)
        self._steady = (list(present), gains_used) if fixed else None  # another pattern moved P on
        self._P_shared = P_out
        return self._set_x(x)

    def _set_x(self, x: list[list[float]]) -> np.ndarray:
        self._x_rows = x
        self._x = np.array(x)
        return self._x * self._si_scale

    def _leave_shared(self) -> None:
        """Hand the shared covariance over to the stacked per-axis arrays of the general path."""
        self._steady = None
        self._x = np.array(self._x_rows)
        self._P = np.repeat(np.array(self._P_shared)[None], self.n_axes, axis=0)
        self._P_shared = None

    @property
    def state_model(self) -> np.ndarray:
        """(n_axes, 3) state in the preset's own units (per model step, not per second)."""
        return np.array(self._x)

    @property
    def state_si(self) -> np.ndarray:
        """(n_axes, 3) = [x m, ẋ m/s, ẍ m/s²] per axis."""
        return np.array(self._x) * self._si_scale

    @property
    def P(self) -> np.ndarray:
        """(n_axes, 3, 3) covariances in the preset's own units (as filterpy holds them)."""
        if self._P_shared is not None:
            return np.repeat(np.array(self._P_shared)[None], self.n_axes, axis=0)
        return np.array(self._P)

    @property
    def P_si(self) -> np.ndarray:
        """(n_axes, 3, 3) covariances in SI units: D P D with D = diag(1, s, s²)."""
        return self.P * np.multiply.outer(self._si_scale, self._si_scale)
