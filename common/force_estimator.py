"""Sensorless contact-force estimator: the data-driven IT2 Takagi–Sugeno fuzzy model of §II-C (Algorithm 1).

Input: the Kalman-filtered slave state X̂_s (common.kalman, one row per control tick) reduced to the
features of `state_features`: the normal-axis state [z, ż, z̈] and the surface's material as a one-hot code.
Our simulated iiwa is stiff in position control, so its kinematic state is the same whatever it presses
on; the environment therefore enters as a known context (the scenario names the surface, as it names the
task), and one model serves all three materials. Output: the normal contact force F̂_se,z in newtons.

Fit (Algorithm 1):
1. z-score normalisation (scikit-learn `StandardScaler`) and LDA (`LinearDiscriminantAnalysis`) whose
   categories are material × contact phase (free / in contact), so its ≤ 5 discriminant axes separate
   the environments and the contact phases (paper Fig. 6). LDA's within-class covariance is shrunk
   (Ledoit–Wolf, solver "eigen") because the one-hot code is constant within each category.
2. Subtractive clustering (Chiu 1994) in the LDA space picks the number of rules p. It is O(N²), so it
   runs on at most `max_cluster_samples` points drawn uniformly without replacement with a seeded
   Generator (`common.fuzzy.bounded_subsample`).
3. FCM (Eq. 15–19, standard Σωᵐ denominator) on all training points, started from the subtractive
   centres, gives the rule centres c_j.
4. Interval type-2 firing strengths (Eq. 20): the memberships of Eq. 19 for the FCM centres evaluated with
   two fuzzifiers m_a < m_b (1.15 and 1.5 by default: sharper partitions than FCM's m = 2 follow the
   contact kink better); the lower membership is their element-wise minimum, the upper their maximum,
   so 0 ≤ ω̲ ≤ ω̄ ≤ 1.
5. Type reduction (Eq. 24): ω̃_j = b̲ ω̲_j + b̄ ω̄_j with constant b̲ ∈ [0, 1], b̄ = 1 − b̲, chosen from a
   small grid by training error.
6. Consequents M_j by weighted RLS with forgetting σ (standard form of Eq. 22–23), each sample weighted
   by the rule's normalised firing strength λ_j = ω̃_j / Σ_k ω̃_k; regressor X̂*_s = [1, z-scored
   features] (all features, not only the LDA axes, which drop within-category detail).
7. Output (Eq. 21), normalised by the total firing strength: F̂ = Σ_j ω̃_j M_j X̂*_s / Σ_j ω̃_j.

The class is pure (no I/O, no clocks); `to_arrays` / `from_arrays` give a plain dict of arrays, and the
module-level `save_estimator` / `load_estimator` write and read it as one `.npz` file.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from common.fuzzy import bounded_subsample, fcm, fcm_memberships, subtractive_clustering, wrls_step

MATERIAL_CODES = ("hard_silicon", "soft_silicon", "sponge")
"""Materials the estimator knows, in the order of the one-hot code."""
FEATURE_NAMES = ("z_m", "z_dot_m_s", "z_ddot_m_s2", *(f"is_{m}" for m in MATERIAL_CODES))
FORMAT_VERSION = 1


def material_one_hot(material: str) -> np.ndarray:
    """(3,) one-hot code of a known material; ValueError otherwise."""
    if material not in MATERIAL_CODES:
        raise ValueError(f"material must be one of {MATERIAL_CODES}, got {material!r}")
    e = np.zeros(len(MATERIAL_CODES))
    e[MATERIAL_CODES.index(material)] = 1.0
    return e


def state_features(X_s_hat: np.ndarray, material_codes: np.ndarray) -> np.ndarray:
    """Estimator features from X̂_s.

    X_s_hat: (N, 3, 3) or (N, 9) per-axis KF states [x, ẋ, ẍ] (axes x, y, z), SI units;
    material_codes: (N, 3) one-hot rows (or one (3,) row for all). Returns (N, len(FEATURE_NAMES)).
    """
    X = np.asarray(X_s_hat, dtype=np.float64).reshape(-1, 3, 3)
    e = np.broadcast_to(np.asarray(material_codes, dtype=np.float64), (len(X), len(MATERIAL_CODES)))
    return np.column_stack([X[:, 2, :], e])


@dataclass(frozen=True)
class EstimatorSettings:
    """Hyper-parameters of the fit; defaults are the shipped model's."""

    radius: float = 0.45
    """Subtractive clustering radius r_a in the unit box of the LDA space."""
    max_cluster_samples: int = 1500
    """Bound on the points subtractive clustering sees (its cost is quadratic)."""
    m_fcm: float = 2.0
    """FCM fuzzifier for the centres (Eq. 15–19)."""
    m_lower: float = 1.15
    m_upper: float = 1.5
    """The two fuzzifiers whose memberships bound the IT2 firing interval (Eq. 20)."""
    b_grid: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    """Candidates for b̲ (Eq. 24), b̄ = 1 − b̲."""
    sigma: float = 1.0
    """WRLS forgetting factor σ (Eq. 22–23) for the fit; 1 = no forgetting."""
    online_sigma: float = 0.999
    """Forgetting factor for `update` (online adaptation)."""
    s0: float = 1e3
    """Initial WRLS covariance S_0 = s0 · I."""
    fcm_tol: float = 1e-5
    fcm_max_iter: int = 200
    lda_shrinkage: str | float = "auto"

    def __post_init__(self) -> None:
        if not 1.0 < self.m_lower < self.m_upper:
            raise ValueError(f"need 1 < m_lower < m_upper, got {self.m_lower!r}, {self.m_upper!r}")
        if not 0.0 < self.sigma <= 1.0 or not 0.0 < self.online_sigma <= 1.0:
            raise ValueError("sigma and online_sigma must lie in (0, 1]")
        if not all(0.0 <= b <= 1.0 for b in self.b_grid) or not self.b_grid:
            raise ValueError(f"b_grid must hold values in [0, 1], got {self.b_grid!r}")
        if self.max_cluster_samples < 2:
            raise ValueError(f"max_cluster_samples must be >= 2, got {self.max_cluster_samples}")


@dataclass
class ForceEstimator:
    """A fitted T–S fuzzy force model; interval type-2 unless `m_lower == m_upper` (type-1)."""

    mean: np.ndarray  # (d,) z-score mean
    scale: np.ndarray  # (d,) z-score standard deviation
    lda_A: np.ndarray  # (q, d) LDA as an affine map of z-scored features: u = A x_z + a
    lda_a: np.ndarray  # (q,)
    centres: np.ndarray  # (p, q) rule centres c_j in the LDA space
    m_lower: float
    m_upper: float
    b_lower: float  # b̲ of Eq. 24 (b̄ = 1 − b̲)
    theta: np.ndarray  # (p, n, 1) consequents M_jᵀ, n = d + 1
    S: np.ndarray  # (p, n, n) WRLS covariances
    online_sigma: float = 0.999
    feature_names: tuple[str, ...] = FEATURE_NAMES
    meta: dict = field(default_factory=dict)

    # --- construction -------------------------------------------------------------------------------

    @classmethod
    def fit(
        cls,
        X: np.ndarray,
        y: np.ndarray,
        categories: np.ndarray,
        settings: EstimatorSettings | None = None,
        seed: int = 0,
    ) -> ForceEstimator:
        """Algorithm 1 on features X (N, d), measured normal force y (N,) and LDA categories (N,)."""
        from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
        from sklearn.preprocessing import StandardScaler

        s = settings or EstimatorSettings()
        X, y = _check_xy(X, y)
        categories = np.asarray(categories)
        if categories.shape != (len(X),) or len(np.unique(categories)) < 2:
            raise ValueError("categories must give one label per row, at least two distinct")
        scaler = StandardScaler().fit(X)  # z-score normalisation
        scale = np.where(scaler.scale_ > 0, scaler.scale_, 1.0)
        Xz = (X - scaler.mean_) / scale
        lda = LinearDiscriminantAnalysis(solver="eigen", shrinkage=s.lda_shrinkage).fit(Xz, categories)
        a = lda.transform(np.zeros((1, Xz.shape[1])))[0]
        A = (lda.transform(np.eye(Xz.shape[1])) - a).T  # exact: LDA's transform is affine
        U = Xz @ A.T + a
        sub = bounded_subsample(len(U), s.max_cluster_samples, seed)
        C0 = subtractive_clustering(U[sub], radius=s.radius)
        U0 = fcm_memberships(U, C0, s.m_fcm)
        C, _, fcm_iter = fcm(U, U0, m=s.m_fcm, tol=s.fcm_tol, max_iter=s.fcm_max_iter)  # Eq. 15–19
        base = cls(
            mean=scaler.mean_.copy(),
            scale=scale,
            lda_A=A,
            lda_a=a,
            centres=C,
            m_lower=s.m_lower,
            m_upper=s.m_upper,
            b_lower=0.5,
            theta=np.zeros((len(C), Xz.shape[1] + 1, 1)),
            S=np.zeros((len(C), Xz.shape[1] + 1, Xz.shape[1] + 1)),
            online_sigma=s.online_sigma,
            meta={"fcm_iterations": fcm_iter, "cluster_samples": len(sub), "n_train": len(X)},
        )
        best: ForceEstimator | None = None
        best_err = np.inf
        for b in s.b_grid:
            cand = base.refit_consequents(X, y, b_lower=b, sigma=s.sigma, s0=s.s0)
            err = float(np.mean((cand.predict(X) - y) ** 2))
            if err < best_err:
                best, best_err = cand, err
        assert best is not None
        best.meta["train_rmse_n"] = float(np.sqrt(best_err))
        return best

    def with_fuzzifiers(self, m_lower: float, m_upper: float) -> ForceEstimator:
        """Same preprocessing and rules, other fuzzifiers (m_lower == m_upper: a type-1 system);
        the consequents must be refitted (`refit_consequents`)."""
        if not 1.0 < m_lower <= m_upper:
            raise ValueError(f"need 1 < m_lower <= m_upper, got {m_lower!r}, {m_upper!r}")
        return replace(self, m_lower=m_lower, m_upper=m_upper, meta=dict(self.meta))

    def refit_consequents(
        self,
        X: np.ndarray,
        y: np.ndarray,
        *,
        b_lower: float | None = None,
        sigma: float = 1.0,
        s0: float = 1e3,
    ) -> ForceEstimator:
        """A copy whose consequents are fitted afresh by WRLS (Eq. 22–23) over (X, y) in order."""
        X, y = _check_xy(X, y)
        n = X.shape[1] + 1
        p = len(self.centres)
        est = replace(
            self,
            b_lower=self.b_lower if b_lower is None else float(b_lower),
            theta=np.zeros((p, n, 1)),
            S=np.repeat(s0 * np.eye(n)[None], p, axis=0),
            meta=dict(self.meta),
        )
        est._wrls(X, y, sigma)
        return est

    # --- inference ----------------------------------------------------------------------------------

    def _regressors(self, X: np.ndarray) -> np.ndarray:
        Xz = (X - self.mean) / self.scale
        return np.column_stack([np.ones(len(Xz)), Xz]), Xz @ self.lda_A.T + self.lda_a

    def firing_interval(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) firing strengths (N, p) of Eq. 20 for features X (N, d)."""
        _, U = self._regressors(np.atleast_2d(np.asarray(X, dtype=np.float64)))
        return self._interval(U)

    def _interval(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        wa = fcm_memberships(U, self.centres, self.m_lower)  # Eq. 19 with m_a
        if self.m_upper == self.m_lower:
            return wa, wa
        wb = fcm_memberships(U, self.centres, self.m_upper)  # Eq. 19 with m_b
        return np.minimum(wa, wb), np.maximum(wa, wb)  # Eq. 20: [ω̲, ω̄]

    def _normalised_strength(self, U: np.ndarray) -> np.ndarray:
        lower, upper = self._interval(U)
        w = self.b_lower * lower + (1.0 - self.b_lower) * upper  # Eq. 24, b̲ + b̄ = 1
        return w / w.sum(axis=1, keepdims=True)  # λ_j = ω̃_j / Σ_k ω̃_k

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Estimated normal force F̂_se,z (N,) for features X (N, d)."""
        Xa, U = self._regressors(np.atleast_2d(np.asarray(X, dtype=np.float64)))
        lam = self._normalised_strength(U)
        y_rules = np.einsum("in,pn->ip", Xa, self.theta[:, :, 0])  # M_j X̂*_s per rule
        return np.sum(lam * y_rules, axis=1)  # Eq. 21, normalised by Σ ω̃

    def compile(self) -> CompiledEstimator:
        """A single-sample fast path with the affine maps folded together (same maths as `predict`)."""
        return CompiledEstimator(self)

    # --- online update ------------------------------------------------------------------------------

    def update(self, X: np.ndarray, y: np.ndarray) -> None:
        """Adapt the consequents online to new samples (WRLS with forgetting `online_sigma`), in place."""
        X, y = _check_xy(X, y)
        self._wrls(X, y, self.online_sigma)

    def _wrls(self, X: np.ndarray, y: np.ndarray, sigma: float) -> None:
        Xa, U = self._regressors(X)
        lam = self._normalised_strength(U)
        for i in range(len(Xa)):  # Algorithm 1: augment, then update every rule (Eq. 22–23)
            wrls_step(self.theta, self.S, Xa[i], y[i : i + 1], lam[i], sigma)

    # --- persistence (pure: arrays in, arrays out) --------------------------------------------------

    @property
    def rules(self) -> int:
        """The number of rules p."""
        return len(self.centres)

    def to_arrays(self) -> dict[str, np.ndarray]:
        scalars = {
            "m_lower": self.m_lower,
            "m_upper": self.m_upper,
            "b_lower": self.b_lower,
            "online_sigma": self.online_sigma,
            "feature_names": list(self.feature_names),
            "format_version": FORMAT_VERSION,
            "meta": self.meta,
        }
        return {
            "mean": self.mean,
            "scale": self.scale,
            "lda_A": self.lda_A,
            "lda_a": self.lda_a,
            "centres": self.centres,
            "theta": self.theta,
            "S": self.S,
            "header": np.array(json.dumps(scalars, sort_keys=True)),
        }

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> ForceEstimator:
        h = json.loads(str(d["header"]))
        if h.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"estimator format {h.get('format_version')!r}, expected {FORMAT_VERSION}")
        return cls(
            mean=np.asarray(d["mean"], dtype=np.float64),
            scale=np.asarray(d["scale"], dtype=np.float64),
            lda_A=np.asarray(d["lda_A"], dtype=np.float64),
            lda_a=np.asarray(d["lda_a"], dtype=np.float64),
            centres=np.asarray(d["centres"], dtype=np.float64),
            m_lower=float(h["m_lower"]),
            m_upper=float(h["m_upper"]),
            b_lower=float(h["b_lower"]),
            theta=np.asarray(d["theta"], dtype=np.float64).copy(),
            S=np.asarray(d["S"], dtype=np.float64).copy(),
            online_sigma=float(h["online_sigma"]),
            feature_names=tuple(h["feature_names"]),
            meta=dict(h["meta"]),
        )


class CompiledEstimator:
    """One sample at a time with as few numpy calls as possible: the master's per-tick path."""

    def __init__(self, est: ForceEstimator) -> None:
        inv = 1.0 / est.scale
        # u = A ((x − μ)/s) + a = (A/s) x + (a − A μ/s); y_j = θ_j0 + θ_j,1: · (x − μ)/s likewise.
        self._A = est.lda_A * inv
        self._a = est.lda_a - self._A @ est.mean
        th = est.theta[:, :, 0]
        self._W = th[:, 1:] * inv  # (p, d)
        self._w0 = th[:, 0] - self._W @ est.mean  # (p,)
        self._C = est.centres
        self._ea = -1.0 / (est.m_lower - 1.0)
        self._eb = -1.0 / (est.m_upper - 1.0)
        self._bl = est.b_lower
        self._type1 = est.m_lower == est.m_upper

    def __call__(self, x: np.ndarray) -> float:
        """F̂_se,z for one feature vector x (d,)."""
        u = self._A @ x + self._a
        d2 = np.maximum(((self._C - u) ** 2).sum(axis=1), 1e-24)
        y = self._W @ x + self._w0  # M_j X̂*_s
        wa = d2**self._ea
        wa /= wa.sum()  # Eq. 19, m_a
        if self._type1:
            return float(wa @ y)
        wb = d2**self._eb
        wb /= wb.sum()  # Eq. 19, m_b
        w = self._bl * np.minimum(wa, wb) + (1.0 - self._bl) * np.maximum(wa, wb)  # Eq. 20, Eq. 24
        return float(w @ y / w.sum())  # Eq. 21


def _check_xy(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64).ravel()
    if X.ndim != 2 or len(X) != len(y) or len(X) == 0:
        raise ValueError(f"X must be (N, d) and y (N,) with N > 0, got {X.shape} and {y.shape}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(y))):
        raise ValueError("X and y must be finite")
    return X, y


def settings_dict(s: EstimatorSettings) -> dict:
    """The settings as JSON-able values."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(s).items()}


def save_estimator(est: ForceEstimator, path: str | Path) -> Path:
    """Write the estimator to one `.npz` file (atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **est.to_arrays())
    tmp.replace(path)
    return path


def load_estimator(path: str | Path) -> ForceEstimator:
    """Read an estimator written by `save_estimator`."""
    with np.load(Path(path), allow_pickle=False) as d:
        return ForceEstimator.from_arrays({k: d[k] for k in d.files})
