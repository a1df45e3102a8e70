"""DDPG agents of §II-B: paper settings, observation features, and numpy inference of the tiny actors.

Pure code (no I/O except `load_actor`, which reads one model file; no clocks, no autograd). Training lives
in teleop/train.py (stable-baselines3); the live path (slave station) runs the exported actor here.

Agents, per Cartesian axis with weights shared across axes (DESIGN.md §2):

- DDPG1 restoration, Eq. 7–12. Action a (m, bound [−1, 1]) corrects the received position: x_mf = x_d + a.
  `ddpg` (the paper's): observation (ẋ_d / V_SCALE, ẍ_d / A_SCALE) from the received fused state; it cannot
  know the delay, so one model fits one delay. `ddpg_age` (our extension): observation
  (ẋ_d·age / D_SCALE, ½ẍ_d·age² / D_SCALE, age / 1 s) with age = the measured message age. The products are
  the kinematic displacements over the age, so the paper-sized actor (3 ReLU units) can express an
  age-dependent gain, which it could not do from (ẋ_d, ẍ_d, age) with one hidden layer of three.
- DDPG2 arbitration, Eq. 13–14. Observation per axis: φ = atanh(2·w_ls − 1) in ±LOGIT_CLIP, with
  w_ls = clip(e_m / (e_m − e_c), 0, 1), e_m = x_mf − x_ref, e_c = x_cpf − x_ref against the known target:
  Eq. 13 solved for the weight that zeroes X_e2 this tick, or the nearer source when the target does not
  lie between them. Why: the earlier observation (|e_m|, |e_c|) threw the errors' signs away, so the agent
  could only follow the better source; when the sources miss the target on opposite sides (the restored
  master leads, the co-pilot's filter lags) a blend cancels most of the error, and that is where the
  windowed oracle gained its factor of 2 on the triple-pilot run. Measured on development seeds of that
  run (not the reported ones), fitting the actor directly on the blend error: magnitudes only, the best
  3-unit actor stays at 1.6× the oracle; signed errors need a wide actor (two layers of 16: 1.0×); φ makes
  the per-step optimum one straight line in the actor's tanh space (u = φ), which the paper's
  one hidden layer of three represents (1.0×). Adding |e_m|, |e_c| beside φ let DDPG drift from that line
  (2.1× in one trial), so φ is the whole observation. The agent thus learns a monotone map from a
  closed-form weight; the training table reports that closed form as the baseline `least_squares`.
  The agent picks the weight it wants now; the rate limiter that follows (from `initial_copilot_weight`)
  is a safety shell outside its loop. Trained with the limiter inside the loop (and the applied weight in
  the observation), one action moves one step's reward 50× less than it moves the target, and DDPG
  learned nothing better than `fixed_half` (measured: 18.0 mm held-out against 19.2 mm). The actor's
  tanh output maps to an absolute co-pilot weight w = lo + (hi − lo)·(tanh(u) + 1)/2 in
  `weight_bounds` = [lo, hi], so Remark 3's bounds change without retraining (w_ls is computed on [0, 1];
  the bounds only rescale the output).

Rewards use |X_e| (DESIGN.md §3): `paper` is Eq. 12/14 with the magnitude fix, `dense` is −|X_e| in metres.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from common.numerics import clip

V_SCALE_M_S = 0.1  # velocity feature scale
A_SCALE_M_S2 = 0.5  # acceleration feature scale
D_SCALE_M = 0.05  # displacement feature scale (ddpg_age)
AGE_SCALE_S = 1.0
E_SCALE_M = 0.05  # arbitration error feature scale
LOGIT_CLIP = 3.0  # arbitration: atanh(2·w_ls − 1) clipped to ±3 (w_ls within [0.0025, 0.9975])
LS_MIN_GAP_M = 1e-5  # sources closer than this: the weight does not matter, φ = 0 (w_ls = ½)
FEATURE_CLIP = 5.0  # restoration features are clipped to ±5 (about 8 σ of what training episodes show)
DENSE_REWARD_SCALE_M = 1.0  # dense reward: −|X_e| in metres

RESTORATION_MODES = ("ddpg", "ddpg_age")
REWARDS = ("paper", "dense")
OBS_DIM = {"ddpg": 2, "ddpg_age": 3, "arbitration": 1}
MODEL_FORMAT = 1
WIDE_CRITIC_HIDDEN = (64, 64)
"""The critic we train with by default. The paper's 5-5-5-2 ReLU critic dies on these tasks (measured: 10 %
of the 2-unit layer's ReLUs active after 3000 steps, dQ/da = 0, the actor never moves from its
initialisation, held-out RMSE ≈ 0.55 m); only the critic is widened, the shipped actor keeps the paper's
one hidden layer of three. `teleop train --critic paper` trains with the paper's critic."""


@dataclass(frozen=True)
class PaperDdpgSettings:
    """DDPG settings of §III-A as DESIGN.md §2 reads them (MATLAB rlDDPGAgentOptions names)."""

    actor_hidden: tuple[int, ...] = (3,)  # one hidden layer of three neurons
    critic_hidden: tuple[int, ...] = (5, 5, 5, 2)  # three hidden layers of five plus a layer of two
    gamma: float = 0.99
    batch_size: int = 100
    buffer_size: int = 10_000
    noise_variance: float = 0.01  # OU noise "Variance", used as MATLAB does: the Gaussian increment's scale
    noise_variance_decay: float = 1e-5  # multiplied by (1 − decay) every step
    noise_mean_attraction: float = 0.15  # MATLAB's MeanAttractionConstant default
    episodes: int = 20
    steps_per_episode: int = 2000
    step_s: float = 0.01
    learning_rate: float = 1e-3
    tau: float = 0.005  # target smoothing (SB3 default; MATLAB's TargetSmoothFactor default is 1e-3)
    learning_starts: int = 100

    def trained(self, critic: str) -> PaperDdpgSettings:
        """Settings of a training run: critic "paper" keeps 5-5-5-2, "wide" uses WIDE_CRITIC_HIDDEN."""
        if critic == "paper":
            return self
        if critic == "wide":
            return replace(self, critic_hidden=WIDE_CRITIC_HIDDEN)
        raise ValueError(f"critic must be 'paper' or 'wide', got {critic!r}")

    @property
    def total_steps(self) -> int:
        return self.episodes * self.steps_per_episode


def paper_reward(error_m: np.ndarray | float) -> np.ndarray:
    """Eq. 12 / Eq. 14 with |X_e|: −10|e| above 0.1 m, 2 within (0.01, 0.1] m, 10 within 1 cm."""
    e = np.abs(np.asarray(error_m, dtype=np.float64))
    return np.where(e > 0.1, -10.0 * e, np.where(e > 0.01, 2.0, 10.0))


def dense_reward(error_m: np.ndarray | float, scale_m: float = DENSE_REWARD_SCALE_M) -> np.ndarray:
    """The dense variant: −|X_e| / scale (default: in metres)."""
    return -np.abs(np.asarray(error_m, dtype=np.float64)) / scale_m


def reward(kind: str, error_m: np.ndarray | float, dense_scale_m: float = DENSE_REWARD_SCALE_M) -> np.ndarray:
    if kind == "paper":
        return paper_reward(error_m)
    if kind == "dense":
        return dense_reward(error_m, dense_scale_m)
    raise ValueError(f"unknown reward {kind!r}; expected one of {REWARDS}")


# ---------------------------------------------------------------- observations (shared by env and live path)


def _clip_inplace(obs: np.ndarray, lo: float, hi: float) -> np.ndarray:
    np.minimum(obs, hi, out=obs)
    return np.maximum(obs, lo, out=obs)


def restoration_obs(mode: str, X_d: np.ndarray, age_s: float | np.ndarray) -> np.ndarray:
    """Observation rows (n_axes, OBS_DIM[mode]) from received states X_d (n_axes, 3) and the message age.

    Features are clipped to ±FEATURE_CLIP, the range training covers (a filter's start-up transient lies
    far outside it). Written with preallocated arrays: this runs on every slave tick."""
    X_d = np.asarray(X_d, dtype=np.float64)
    v, a = X_d[..., 1], X_d[..., 2]
    if mode == "ddpg":
        obs = np.empty((*v.shape, 2))
        np.multiply(v, 1.0 / V_SCALE_M_S, out=obs[..., 0])
        np.multiply(a, 1.0 / A_SCALE_M_S2, out=obs[..., 1])
    elif mode == "ddpg_age":
        age = age_s if np.isscalar(age_s) else np.asarray(age_s, dtype=np.float64)
        obs = np.empty((*v.shape, 3))
        np.multiply(v, age / D_SCALE_M, out=obs[..., 0])
        np.multiply(a, 0.5 * age**2 / D_SCALE_M, out=obs[..., 1])
        obs[..., 2] = age / AGE_SCALE_S
    else:
        raise ValueError(f"unknown restoration mode {mode!r}; expected one of {RESTORATION_MODES}")
    return _clip_inplace(obs, -FEATURE_CLIP, FEATURE_CLIP)


def arbitration_obs(x_mf_m: np.ndarray, x_cpf_m: np.ndarray, x_ref_m: np.ndarray) -> np.ndarray:
    """Observation rows (n_axes, 1) (a scalar axis: (1, 1)): φ = atanh(2·w_ls − 1), within ±LOGIT_CLIP.

    With e_m, e_c the sources' errors, 2·w_ls − 1 = (e_m + e_c) / (e_m − e_c) before the clip to [0, 1],
    which the clip to ±tanh(LOGIT_CLIP) includes; sources closer than LS_MIN_GAP_M give φ = 0 (w_ls = ½).
    Few numpy calls: this runs on every slave tick."""
    x_mf_m = np.array(x_mf_m, dtype=np.float64, ndmin=1)  # a scalar axis gives one row
    gap = x_mf_m - x_cpf_m  # e_m − e_c
    q = x_mf_m + x_cpf_m  # e_m + e_c, after subtracting 2·x_ref
    q -= x_ref_m
    q -= x_ref_m
    near = np.abs(gap) <= LS_MIN_GAP_M
    np.divide(q, gap, out=q, where=~near)  # Eq. 13 solved for X_e2 = 0
    q[near] = 0.0
    lim = np.tanh(LOGIT_CLIP)
    np.clip(q, -lim, lim, out=q)
    return np.arctanh(q, out=q)[..., None]


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def restoration_obs_rows(mode: str, X_d: list[list[float]], age_s: float) -> list[list[float]]:
    """`restoration_obs` for one tick's axes in Python floats (the live path: 3 axes, where numpy's per-call
    cost is most of the work); the same expressions, equal to the array version (tests/test_ddpg.py)."""
    c = FEATURE_CLIP
    if mode == "ddpg":
        kv, ka = 1.0 / V_SCALE_M_S, 1.0 / A_SCALE_M_S2
        return [[_clip(v * kv, -c, c), _clip(a * ka, -c, c)] for _, v, a in X_d]
    if mode == "ddpg_age":
        kv, ka, kt = age_s / D_SCALE_M, 0.5 * age_s**2 / D_SCALE_M, _clip(age_s / AGE_SCALE_S, -c, c)
        return [[_clip(v * kv, -c, c), _clip(a * ka, -c, c), kt] for _, v, a in X_d]
    raise ValueError(f"unknown restoration mode {mode!r}; expected one of {RESTORATION_MODES}")


def arbitration_obs_rows(
    x_mf_m: list[float], x_cpf_m: list[float], x_ref_m: list[float]
) -> list[list[float]]:
    """`arbitration_obs` for one tick's axes in Python floats (the live path)."""
    lim = math.tanh(LOGIT_CLIP)
    out = []
    for m, c, r in zip(x_mf_m, x_cpf_m, x_ref_m, strict=True):
        gap = m - c
        q = 0.0 if abs(gap) <= LS_MIN_GAP_M else (m + c - r - r) / gap  # Eq. 13 solved for X_e2 = 0
        out.append([math.atanh(_clip(q, -lim, lim))])
    return out


def actor_forward_rows(p: ActorParams, rows: list[list[float]]) -> list[float]:
    """`actor_forward` for a few observation rows in Python floats, first action component of each."""
    layers = p.layer_rows
    last = len(layers) - 1
    out = []
    for h in rows:
        for k, (W, b) in enumerate(layers):
            z = []
            for w_row, b_k in zip(W, b, strict=True):
                s = 0  # as Python 3.11's `sum` (from int 0, left to right; 3.12 compensates), no generator
                for w, x in zip(w_row, h, strict=True):
                    s += w * x
                z.append(s + b_k)
            h = [math.tanh(v) for v in z] if k == last else [v if v > 0.0 else 0.0 for v in z]
        out.append(p.low + 0.5 * (h[0] + 1.0) * (p.high - p.low))
    return out


def weight_from_action(action: np.ndarray, weight_bounds: tuple[float, float]) -> np.ndarray:
    """Absolute co-pilot weight w = lo + (hi − lo)·(tanh(u) + 1)/2 from the actor's tanh output."""
    lo, hi = weight_bounds
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(f"weight_bounds must satisfy 0 <= lo <= hi <= 1, got {weight_bounds}")
    t = clip(action, -1.0, 1.0)
    return lo + (hi - lo) * 0.5 * (t + 1.0)


# ---------------------------------------------------------------- the actor, in numpy


@dataclass(frozen=True)
class ActorParams:
    """A ReLU MLP with a tanh output (SB3's DDPG actor), its action scaled to [low, high]."""

    weights: tuple[np.ndarray, ...]  # each (out, in)
    biases: tuple[np.ndarray, ...]
    low: float
    high: float
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.weights) != len(self.biases) or not self.weights:
            raise ValueError("actor needs as many bias vectors as weight matrices, at least one")
        for k, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if W.ndim != 2 or b.shape != (W.shape[0],):
                raise ValueError(f"layer {k}: weight {W.shape} and bias {b.shape} do not fit")
            if k and W.shape[1] != self.weights[k - 1].shape[0]:
                raise ValueError(f"layer {k}: input width {W.shape[1]} != previous output")

    @property
    def obs_dim(self) -> int:
        return int(self.weights[0].shape[1])

    @functools.cached_property
    def layer_rows(self) -> tuple[tuple[list[list[float]], list[float]], ...]:
        """The layers as Python lists, for `actor_forward_rows`."""
        return tuple((W.tolist(), b.tolist()) for W, b in zip(self.weights, self.biases, strict=True))

    @property
    def act_dim(self) -> int:
        return int(self.weights[-1].shape[0])


def actor_forward(p: ActorParams, obs: np.ndarray) -> np.ndarray:
    """Deterministic action for observation rows (n, obs_dim): tanh MLP scaled to [low, high]."""
    h = np.asarray(obs, dtype=np.float64)
    last = len(p.weights) - 1
    for k, (W, b) in enumerate(zip(p.weights, p.biases, strict=True)):
        h = h @ W.T
        h += b
        if k == last:
            np.tanh(h, out=h)
        else:
            np.maximum(h, 0.0, out=h)
    return p.low + 0.5 * (h + 1.0) * (p.high - p.low)


def save_actor(path: str | Path, p: ActorParams) -> None:
    """Write an actor to .npz (layers, action bounds, JSON metadata)."""
    arrays = {f"W{k}": W for k, W in enumerate(p.weights)} | {f"b{k}": b for k, b in enumerate(p.biases)}
    meta = {"format": MODEL_FORMAT, "low": p.low, "high": p.high, "n_layers": len(p.weights)} | p.meta
    np.savez(path, **arrays, meta=np.array(json.dumps(meta)))


class ModelError(ValueError):
    """A model file is missing or does not fit what the caller needs; the message names the file."""


def read_model_npz(path: str | Path, what: str, how_to_make: str) -> tuple[dict, dict[str, np.ndarray]]:
    """The JSON `meta` and float64 arrays of a shipped .npz model; ModelError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"model file not found: {path} ({how_to_make}, or ship it in models/)")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: np.asarray(z[k], dtype=np.float64) for k in z.files if k != "meta"}
    except (OSError, KeyError, ValueError) as exc:
        raise ModelError(f"model file {path} is not a {what}: {exc}") from None
    return meta, arrays


def load_actor(path: str | Path, *, kind: str | None = None) -> ActorParams:
    """Read an actor written by `save_actor`; check its format, `kind` (e.g. "ddpg_age") and shapes."""
    path = Path(path)
    meta, z = read_model_npz(path, "teleop actor", "train it with `teleop train`")
    try:
        n = int(meta["n_layers"])
        weights = tuple(z[f"W{k}"] for k in range(n))
        biases = tuple(z[f"b{k}"] for k in range(n))
    except (KeyError, ValueError) as exc:
        raise ModelError(f"model file {path} is not a teleop actor: {exc}") from None
    if meta.get("format") != MODEL_FORMAT:
        raise ModelError(f"model file {path} has format {meta.get('format')}, expected {MODEL_FORMAT}")
    extra = {k: v for k, v in meta.items() if k not in ("format", "low", "high", "n_layers")}
    try:
        p = ActorParams(weights, biases, float(meta["low"]), float(meta["high"]), extra)
    except ValueError as exc:
        raise ModelError(f"model file {path}: {exc}") from None
    if kind is not None:
        if extra.get("kind") != kind:
            raise ModelError(f"model file {path} holds a {extra.get('kind')!r} agent, expected {kind!r}")
        if p.obs_dim != OBS_DIM[kind] or p.act_dim != 1:
            raise ModelError(
                f"model file {path}: actor maps {p.obs_dim} → {p.act_dim}, expected {OBS_DIM[kind]} → 1"
            )
        if kind == "arbitration" and (p.low, p.high) != (-1.0, 1.0):
            # the slave maps the raw tanh action u ∈ [−1, 1] onto weight_bounds itself (common.control)
            raise ModelError(
                f"model file {path}: an arbitration actor must act in [-1, 1], got [{p.low}, {p.high}]"
            )
    return p


def settings_dict(s: PaperDdpgSettings) -> dict:
    return asdict(s)
