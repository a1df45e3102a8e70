"""Gymnasium environments for the two DDPG agents, built on the stations' own pieces.

Each episode simulates one Cartesian axis (weights are shared across axes, DESIGN.md §2; the axis is drawn
per episode) with the real code: `common.operators.SyntheticOperator` (task path, tremor, lag, subjective
errors, attentive co-pilot) → `common.kalman.FusionKalman` (the master fusion X_mc, the co-pilot filter
X_cpf) → `common.link.Link` (delay, jitter, loss, head-of-line blocking) → the slave's view per control tick
of 0.01 s: the latest released message and its measured age (tick time − send time), exactly as
`slave_station.station.SlaveStation` consumes them (messages released before a tick are consumed at it).
The slave's robot tracking is not part of either agent's loop, so PyBullet does not run here.

Because the agents' actions do not change the operators or the link, the whole episode's signals are
computed at `reset` and `step` only indexes them: fast enough to train at the paper's budget on one core.

Episodes draw the task (shape circle/figure8/line, radius 0.05–0.15 m, period 6–14 s), the axis (x or y,
the axes that move), 1–3 masters (tremor 0.05–0.2 mm, lag 0–0.1 s), 0–3 master errors and 0–2 co-pilot
errors (±2–7 cm over 1.5–3 s, the co-pilot attentive with probability 0.7) and the seeds. `options` fix any
of them (see `EpisodeSpec`).

- `teleop/Restoration-v0` (`RestorationEnv`, DDPG1). Observation: `common.ddpg.restoration_obs`
  (dimensionless; `ddpg`: ẋ_d / 0.1 m/s, ẍ_d / 0.5 m/s²; `ddpg_age`: ẋ_d·age / 5 cm, ½ẍ_d·age² / 5 cm,
  age / 1 s). Action: the correction a in metres, Box[−1, 1] (Eq. 7–11), x_mf = x_d + a. Reward r1 on
  X_e1 = x_mc − x_mf (Eq. 12 with |X_e1|, or the dense −|X_e1| in metres). `ddpg` trains on one delay
  (`delay_s`, default 0.5 s each way); `ddpg_age` on delays uniform in 0–1 s with jitter 0–50 ms and loss
  0–2 % (TCP-like).
- `teleop/Arbitration-v0` (`ArbitrationEnv`, DDPG2). X_mf is the received master state restored by linear
  extrapolation over the measured age (the agent must not depend on one restoration model), X_cpf comes over
  the LAN. Observation: `common.ddpg.arbitration_obs`, Box[−3, 3]: φ = atanh(2·w_ls − 1), the per-step
  least-squares weight w_ls = clip(e_m / (e_m − e_c), 0, 1) (e = source − x_ref) in the actor's tanh space.
  Action: tanh-space u in Box[−1, 1], mapped to the absolute co-pilot weight in `weight_bounds`
  (`common.ddpg.weight_from_action`). With `max_weight_rate_per_s` set, the weight moves from
  `initial_copilot_weight` through `common.control.RateLimiter` inside the loop; training leaves it out
  (None, see common/ddpg.py why); the slave always applies it. Reward r2 on X_e2 = x_sc − x_ref (Eq. 13, 14).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from common.control import RateLimiter, blend, extrapolate
from common.ddpg import (
    DENSE_REWARD_SCALE_M,
    LOGIT_CLIP,
    OBS_DIM,
    RESTORATION_MODES,
    REWARDS,
    arbitration_obs,
    restoration_obs,
    reward,
    weight_from_action,
)
from common.history import HISTORY_LAGS_S
from common.kalman import FusionKalman, make_preset
from common.link import Link, LinkConfig
from common.operators import OperatorSpec, SubjectiveError, SyntheticOperator
from common.task import TaskPath

DT_S = 0.01
SETTLE_S = 1.5  # ticks after the first received message before the episode starts (filters converge)
AXES = ("x", "y", "z")
OBS_LIMIT = 1e3  # observation bound (features are O(1); the bound only keeps the spaces finite)


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode's world; `draw_episode` samples it, `options={"spec": ...}` fixes it."""

    axis: int = 0
    shape: str = "circle"
    radius_m: float = 0.10
    period_s: float = 10.0
    delay_s: float = 0.5
    jitter_s: float = 0.0
    loss: float = 0.0
    masters: tuple[OperatorSpec, ...] = (OperatorSpec(seed=1), OperatorSpec(seed=2))
    copilot: OperatorSpec = field(default_factory=lambda: OperatorSpec(seed=3))
    attentive: bool = True
    link_seed: int = 0
    kalman_preset: str = "paper"
    t_offset_s: float = 0.0  # task time of the episode's first step after settling
    sample_jitter_s: float = 0.0
    """Mean lateness of the master's ticks (exponential, capped at 0.9 tick): its operators are sampled and
    its messages stamped (`sample_ns`) that late, as in a loaded distributed run. 0: exact ticks."""


def _errors(rng: np.random.Generator, axis: str, n: int, horizon_s: float) -> tuple[SubjectiveError, ...]:
    out = []
    for _ in range(n):
        dur = float(rng.uniform(1.5, 3.0))
        out.append(
            SubjectiveError(
                start_s=float(rng.uniform(0.0, horizon_s - dur)),
                duration_s=dur,
                amplitude_m=float(rng.choice([-1.0, 1.0]) * rng.uniform(0.02, 0.07)),
                axis=axis,
            )
        )
    return tuple(out)


def draw_episode(
    rng: np.random.Generator, *, vary_delay: bool, delay_s: float, horizon_s: float
) -> EpisodeSpec:
    """Sample a varied episode (see the module docstring for the ranges)."""
    axis = int(rng.integers(0, 2))
    name = AXES[axis]
    n_masters = int(rng.integers(1, 4))
    masters = tuple(
        OperatorSpec(
            seed=int(rng.integers(2**31)),
            tremor_m=float(rng.uniform(5e-5, 2e-4)),
            lag_s=float(rng.uniform(0.0, 0.1)),
            errors=_errors(rng, name, int(rng.integers(0, 4)), horizon_s),
        )
        for _ in range(n_masters)
    )
    copilot = OperatorSpec(
        seed=int(rng.integers(2**31)),
        tremor_m=float(rng.uniform(5e-5, 2e-4)),
        errors=_errors(rng, name, int(rng.integers(0, 3)), horizon_s),
    )
    return EpisodeSpec(
        axis=axis,
        shape=str(rng.choice(["circle", "circle", "figure8", "line"])),
        radius_m=float(rng.uniform(0.05, 0.15)),
        period_s=float(rng.uniform(6.0, 14.0)),
        delay_s=float(rng.uniform(0.0, 1.0)) if vary_delay else delay_s,
        jitter_s=float(rng.uniform(0.0, 0.05)) if vary_delay else 0.0,
        loss=float(rng.uniform(0.0, 0.02)) if vary_delay else 0.0,
        masters=masters,
        copilot=copilot,
        attentive=bool(rng.random() < 0.7),
        link_seed=int(rng.integers(2**31)),
    )


@dataclass(frozen=True)
class EpisodeSignals:
    """Per-tick signals of one axis over an episode, from the slave's point of view."""

    t_s: np.ndarray  # (n,) task time of each slave tick
    x_ref_m: np.ndarray  # (n,) task target
    X_mc: np.ndarray  # (n, 3) fused master state at the tick, as the master just sent it
    X_d: np.ndarray  # (n, 3) latest received master state
    age_s: np.ndarray  # (n,) age of X_d at the tick, from its sample time (= send time without jitter)
    X_cpf: np.ndarray  # (n, 3) latest received co-pilot state (LAN)
    x_d_lagged: np.ndarray  # (n, len(HISTORY_LAGS_S)) received position sampled τ before X_d was


def _filtered(ops: list[SyntheticOperator], axis: int, t_s: np.ndarray, preset_name: str) -> np.ndarray:
    """One axis of the operators' commands through the fusion KF (one scalar row per operator)."""
    z = np.stack([op.positions_m(t_s)[:, axis] for op in ops], axis=1)  # (n, n_obs)
    kf = FusionKalman(make_preset(preset_name, DT_S), n_obs=len(ops), control_dt_s=DT_S, n_axes=1)
    return np.stack([kf.step(zk[:, None])[0] for zk in z])


def _received(link_cfg: LinkConfig, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Index of the latest message consumed at each tick (−1: none yet) and its age in seconds.

    Message k is sent at tick k; at tick j the slave consumes what the link released before j's instant."""
    link: Link[int] = Link(link_cfg)
    period_ns = int(round(DT_S * 1e9))
    latest = np.full(n, -1, dtype=np.int64)
    last = -1
    for j in range(n):
        t = j * period_ns
        for k in link.pop_ready(t - 1):
            last = max(last, k)
        latest[j] = last
        link.push(j, t)  # published at tick j, consumed at j+1 at the earliest
    age = np.where(latest >= 0, (np.arange(n) - latest) * DT_S, np.nan)
    return latest, age


def simulate_episode(spec: EpisodeSpec, n_steps: int) -> EpisodeSignals:
    """Operators → KFs → links → the slave's per-tick view, for one axis, `n_steps` ticks after settling."""
    task = TaskPath(shape=spec.shape, radius_m=spec.radius_m, period_s=spec.period_s)
    lag_ticks = np.rint(np.asarray(HISTORY_LAGS_S) / DT_S).astype(np.int64)  # message k is sent at tick k
    n_lead = int(round((spec.delay_s + spec.jitter_s + SETTLE_S) / DT_S)) + 60  # room for loss / HOL
    n = n_lead + n_steps
    t = spec.t_offset_s + np.arange(n) * DT_S
    masters = [SyntheticOperator(task, m) for m in spec.masters]
    watch = tuple(e for m in spec.masters for e in m.errors) if spec.attentive else ()
    copilot = SyntheticOperator(task, spec.copilot, attentive_to=watch)
    late = np.zeros(n)
    if spec.sample_jitter_s > 0.0:
        rng = np.random.default_rng(spec.link_seed + 7)
        late = np.minimum(rng.exponential(spec.sample_jitter_s, size=n), 0.9 * DT_S)
    t_sample = t + late  # when the master sampled its operators on each tick (its KF still steps DT_S)
    X_mc = _filtered(masters, spec.axis, t_sample, spec.kalman_preset)
    X_cp = _filtered([copilot], spec.axis, t, spec.kalman_preset)
    fwd = LinkConfig(delay_s=spec.delay_s, jitter_s=spec.jitter_s, loss=spec.loss, seed=spec.link_seed)
    latest, age = _received(fwd, n)
    lan_latest, _ = _received(LinkConfig(delay_s=0.0, seed=spec.link_seed + 3), n)
    first = int(np.argmax(latest >= 0))
    start = min(first + int(round(SETTLE_S / DT_S)), n - n_steps)
    sl = slice(start, start + n_steps)
    # TCP-like: every message before the latest has arrived, so message (latest − L) is the history L back
    # (after SETTLE_S the latest index exceeds the longest lag, so the clip at 0 never acts in training).
    # With late ticks the history is looked up by sample time, as SentHistory does, and the horizon runs
    # from the sample time (the slave's `age + send − sample`).
    li = latest[sl]
    if spec.sample_jitter_s > 0.0:
        x_d_lagged = np.stack(
            [np.interp(t_sample[li] - tau, t_sample, X_mc[:, 0]) for tau in HISTORY_LAGS_S], 1
        )
        age_sl = age[sl] - late[li]
    else:
        x_d_lagged = X_mc[np.maximum(li[:, None] - lag_ticks[None, :], 0), 0]
        age_sl = age[sl]
    return EpisodeSignals(
        t_s=t[sl],
        x_ref_m=task.position_m(t[sl])[:, spec.axis],
        X_mc=X_mc[sl],
        X_d=X_mc[li],
        age_s=age_sl,
        X_cpf=X_cp[np.maximum(lan_latest[sl], 0)],
        x_d_lagged=x_d_lagged,
    )


class _EpisodeEnv(gym.Env):
    """Shared episode bookkeeping: draw or take a spec at reset, precompute, index per step."""

    metadata = {"render_modes": []}

    def __init__(
        self, reward_kind: str, episode_steps: int, vary_delay: bool, delay_s: float, kalman_preset: str
    ) -> None:
        if reward_kind not in REWARDS:
            raise ValueError(f"reward_kind must be one of {REWARDS}, got {reward_kind!r}")
        if episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        self.reward_kind = reward_kind
        self.episode_steps = int(episode_steps)
        self.vary_delay = vary_delay
        self.delay_s = float(delay_s)
        self.kalman_preset = kalman_preset
        self.sig: EpisodeSignals | None = None
        self.spec_now: EpisodeSpec | None = None
        self.k = 0

    def _start(self, seed: int | None, options: dict | None) -> None:
        super().reset(seed=seed)
        options = options or {}
        spec = options.get("spec")
        if spec is None:
            horizon = self.episode_steps * DT_S + SETTLE_S + 2.0
            spec = draw_episode(
                self.np_random, vary_delay=self.vary_delay, delay_s=self.delay_s, horizon_s=horizon
            )
            spec = replace(spec, kalman_preset=self.kalman_preset)
        overrides = {k: v for k, v in options.items() if k != "spec"}
        if overrides:
            spec = replace(spec, **overrides)
        self.spec_now = spec
        self.sig = simulate_episode(spec, self.episode_steps)
        self.k = 0

    def _advance(self) -> tuple[bool, bool]:
        self.k += 1
        return False, self.k >= self.episode_steps


class RestorationEnv(_EpisodeEnv):
    """DDPG1: restore the delayed fused master command on one axis (module docstring has the spaces)."""

    def __init__(
        self,
        mode: str = "ddpg",
        reward_kind: str = "paper",
        episode_steps: int = 2000,
        delay_s: float = 0.5,
        kalman_preset: str = "paper",
    ) -> None:
        if mode not in RESTORATION_MODES:
            raise ValueError(f"mode must be one of {RESTORATION_MODES}, got {mode!r}")
        super().__init__(reward_kind, episode_steps, mode == "ddpg_age", delay_s, kalman_preset)
        self.mode = mode
        n = OBS_DIM[mode]
        self.observation_space = spaces.Box(-OBS_LIMIT, OBS_LIMIT, shape=(n,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)  # correction a, metres

    def _obs(self) -> np.ndarray:
        k = min(self.k, self.episode_steps - 1)
        o = restoration_obs(self.mode, self.sig.X_d[k][None], self.sig.age_s[k])[0]
        return np.clip(o, -OBS_LIMIT, OBS_LIMIT).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._start(seed, options)
        return self._obs(), {"axis": AXES[self.spec_now.axis], "delay_s": self.spec_now.delay_s}

    def step(self, action):
        s, k = self.sig, self.k
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        x_mf = s.X_d[k, 0] + a  # Eq. 11: x_mf = x_d + a
        e1 = s.X_mc[k, 0] - x_mf  # X_e1 = X_mc − X_mf
        r = float(reward(self.reward_kind, e1))
        terminated, truncated = self._advance()
        return self._obs(), r, terminated, truncated, {"error_m": e1}


class ArbitrationEnv(_EpisodeEnv):
    """DDPG2: the co-pilot weight on one axis (module docstring has the spaces)."""

    def __init__(
        self,
        reward_kind: str = "paper",
        episode_steps: int = 2000,
        weight_bounds: tuple[float, float] = (0.0, 1.0),
        initial_copilot_weight: float = 0.5,
        max_weight_rate_per_s: float | None = None,
        kalman_preset: str = "paper",
        dense_scale_m: float = DENSE_REWARD_SCALE_M,
    ) -> None:
        super().__init__(reward_kind, episode_steps, True, 0.5, kalman_preset)
        self.dense_scale_m = float(dense_scale_m)
        self.weight_bounds = (float(weight_bounds[0]), float(weight_bounds[1]))
        self.initial_copilot_weight = float(initial_copilot_weight)
        self.max_weight_rate_per_s = max_weight_rate_per_s  # None: no limiter in the agent's loop
        n = OBS_DIM["arbitration"]  # φ, the least-squares weight in the actor's tanh space
        self.observation_space = spaces.Box(-LOGIT_CLIP, LOGIT_CLIP, shape=(n,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)  # tanh(u)
        self._X_mf: np.ndarray | None = None
        self.limiter = self._new_limiter()

    def _new_limiter(self) -> RateLimiter:
        rate = self.max_weight_rate_per_s if self.max_weight_rate_per_s is not None else 1.0 / DT_S
        return RateLimiter(np.array([self.initial_copilot_weight]), rate)

    def _obs(self) -> np.ndarray:
        k = min(self.k, self.episode_steps - 1)
        s = self.sig
        o = np.asarray(arbitration_obs(self._X_mf[k, 0], s.X_cpf[k, 0], s.x_ref_m[k]), dtype=np.float32)
        sp = self.observation_space
        return np.clip(o.reshape(-1), sp.low, sp.high)  # float32 rounding stays inside the space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._start(seed, options)
        s = self.sig
        self._X_mf = extrapolate(s.X_d[:, None, :], s.age_s, order=1)[:, 0, :]
        self.limiter = self._new_limiter()
        return self._obs(), {"axis": AXES[self.spec_now.axis], "delay_s": self.spec_now.delay_s}

    def step(self, action):
        s, k = self.sig, self.k
        target = weight_from_action(np.asarray(action).reshape(-1)[:1], self.weight_bounds)
        w = float(self.limiter.step(target, DT_S)[0])
        x_sc = blend(np.array([w]), s.X_cpf[k][None], self._X_mf[k][None])[0, 0]  # Eq. 13
        e2 = x_sc - s.x_ref_m[k]  # X_e2 = X_sc − X_ref
        r = float(reward(self.reward_kind, e2, self.dense_scale_m))
        terminated, truncated = self._advance()
        return self._obs(), r, terminated, truncated, {"error_m": e2, "weight": w}


gym.register(id="teleop/Restoration-v0", entry_point="teleop.envs:RestorationEnv", max_episode_steps=None)
gym.register(id="teleop/Arbitration-v0", entry_point="teleop.envs:ArbitrationEnv", max_episode_steps=None)
