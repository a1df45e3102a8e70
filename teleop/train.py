"""`teleop train ddpg1|ddpg2`: train the DDPG agents with stable-baselines3 at the paper's settings.

Each run trains one agent per reward (`paper`: Eq. 12/14 with |X_e|; `dense`: −|X_e| in metres), evaluates the
deterministic actors on fixed held-out episodes (RMSE of X_e1 or X_e2), and ships the better as
`<name>.npz` (the numpy actor the slave runs) beside `<name>_<reward>.zip` (the SB3 model), a learning-curve
PNG, and `ddpg_training.json` (settings, seeds, wall times, evaluation of both rewards and of the baselines).

Other agents plug in through `TRAINERS`: add `TRAINERS["force"] = fn` with `fn(args) -> int` and, if they
need flags, `EXTRA_ARGS["force"] = callable(parser)`; `register` builds the choices from the dict.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from common.ddpg import (
    REWARDS,
    ActorParams,
    PaperDdpgSettings,
    actor_forward,
    arbitration_obs,
    save_actor,
    settings_dict,
)
from common.provenance import sha256_file
from teleop import force_eval

log = logging.getLogger(__name__)

EVAL_SEED = 10_000  # held-out evaluation episodes use seeds EVAL_SEED + k (training uses --seed)
EVAL_EPISODES = 6
AGE_STEPS_FACTOR = 1  # the ddpg_age extension trains at the paper's budget too (20 episodes × 2000 steps)
ARB_OVERRIDES: dict = {"gamma": 0.0, "noise_variance": 0.2}
"""Where DDPG2's training leaves the paper's settings (an extension), and why. γ = 0: the arbitration action
does not change the agent's next observation (the rate limiter is outside its loop, common/ddpg.py), so the
only action-dependent part of the return is this step's reward; with γ = 0.99 the critic also fits about
100 steps of other states' rewards, noise 100× the size of the action's own effect. OU scale 0.2 instead of
0.01: with 0.01 the critic sees actions only in a narrow band around the actor's and one training seed of
two stayed on a constant weight over half of φ's range. Development trials (one seed each, paper reward,
held-out RMSE; the per-step least-squares weight reaches 6.01 mm): γ 0.99 / OU 0.01 7.33 mm, γ 0 / OU 0.01
6.14 mm (seed 0) and 9.86 mm (seed 1), γ 0 / OU 0.2 6.24 mm (seed 1). DDPG still fails on some seeds
(seed 2: 10.6 mm with the dense reward), hence several seeds and the held-out choice."""
ARB_SEEDS = 3  # DDPG2 training seeds per reward; the best on the held-out episodes is kept


def decaying_ou_noise(settings: PaperDdpgSettings, dt_s: float):
    """Ornstein–Uhlenbeck exploration whose scale is multiplied by (1 − decay) each step (MATLAB's rule)."""
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    class DecayingOU(OrnsteinUhlenbeckActionNoise):
        def __call__(self) -> np.ndarray:
            out = super().__call__()
            self._sigma = self._sigma * (1.0 - settings.noise_variance_decay)
            return out

    return DecayingOU(
        mean=np.zeros(1),
        sigma=np.full(1, settings.noise_variance),
        theta=settings.noise_mean_attraction,
        dt=dt_s,
    )


def export_actor(model, low: float, high: float, meta: dict) -> ActorParams:
    """The SB3 DDPG actor (Linear/ReLU … Linear/Tanh) as numpy arrays."""
    import torch

    layers = [m for m in model.actor.mu if isinstance(m, torch.nn.Linear)]
    return ActorParams(
        weights=tuple(m.weight.detach().cpu().numpy().astype(np.float64) for m in layers),
        biases=tuple(m.bias.detach().cpu().numpy().astype(np.float64) for m in layers),
        low=low,
        high=high,
        meta=meta,
    )


def evaluate(env, actor: ActorParams | None, episodes: int = EVAL_EPISODES, baseline=None) -> float:
    """RMSE of the env's error (info["error_m"]) over held-out episodes, acting with the numpy actor.

    `baseline(env)` returns an action instead (for reference policies)."""
    errs = []
    for k in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + k)
        done = False
        while not done:
            a = baseline(env) if baseline is not None else actor_forward(actor, obs[None])[0]
            obs, _, term, trunc, info = env.step(np.asarray(a, dtype=np.float32))
            errs.append(info["error_m"])
            done = term or trunc
    return float(np.sqrt(np.mean(np.square(errs))))


class _Curve:
    """Stable-baselines3 callback: episode returns for the learning curve, a tqdm progress bar."""

    def __new__(cls, total: int, label: str, step_ns: list[int] | None = None, progress: bool = True):
        from stable_baselines3.common.callbacks import BaseCallback

        class Curve(BaseCallback):
            def __init__(self) -> None:
                super().__init__()
                self.returns: list[float] = []
                self._acc = 0.0
                self._bar = None

            def _on_training_start(self) -> None:
                if not progress:
                    return
                try:
                    from tqdm import tqdm

                    self._bar = tqdm(total=total, desc=label, unit="step", mininterval=1.0)
                except ImportError:  # the bar is a convenience
                    self._bar = None

            def _on_step(self) -> bool:
                if step_ns is not None:  # the end of each step (env step + gradient step), for the bench
                    step_ns.append(time.perf_counter_ns())
                self._acc += float(self.locals["rewards"][0])
                if self.locals["dones"][0]:
                    self.returns.append(self._acc)
                    log.info("%s episode %d return %.1f", label, len(self.returns), self._acc)
                    self._acc = 0.0
                if self._bar is not None:
                    self._bar.update(1)
                return True

            def _on_training_end(self) -> None:
                if self._bar is not None:
                    self._bar.close()

        return Curve()


def train_one(
    make_env: Callable[[], object],
    settings: PaperDdpgSettings,
    steps: int,
    seed: int,
    label: str,
    step_ns: list[int] | None = None,
    progress: bool = True,
):
    """Train SB3 DDPG on `make_env()` with the paper's settings; return (model, episode returns, wall s).

    `step_ns`, if given, receives perf_counter_ns at the end of every training step; `progress` shows a
    tqdm bar."""
    import torch
    from stable_baselines3 import DDPG

    torch.set_num_threads(1)
    env = make_env()
    model = DDPG(
        "MlpPolicy",
        env,
        learning_rate=settings.learning_rate,
        buffer_size=settings.buffer_size,
        learning_starts=settings.learning_starts,
        batch_size=settings.batch_size,
        tau=settings.tau,
        gamma=settings.gamma,
        action_noise=decaying_ou_noise(settings, settings.step_s),
        policy_kwargs={
            "net_arch": {"pi": list(settings.actor_hidden), "qf": list(settings.critic_hidden)},
            "activation_fn": torch.nn.ReLU,
        },
        seed=seed,
        device="cpu",
        verbose=0,
    )
    curve = _Curve(steps, label, step_ns, progress)
    t = time.perf_counter()
    model.learn(total_timesteps=steps, callback=curve)
    return model, curve.returns, time.perf_counter() - t


def plot_curves(path: Path, curves: dict[str, list[float]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(4.5 * len(curves), 3.5), squeeze=False)
    for ax, (name, r) in zip(axes[0], curves.items(), strict=True):  # one panel per reward: scales differ
        ax.plot(np.arange(1, len(r) + 1), r, marker="o", ms=3)
        ax.set_xlabel("episode")
        ax.set_ylabel("episode return")
        ax.set_title(f"reward {name}", fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def training_settings(critic: str = "wide", overrides: dict | None = None) -> PaperDdpgSettings:
    """The paper's DDPG settings with `critic` (common.ddpg) and an agent's `overrides` applied."""
    return replace(PaperDdpgSettings().trained(critic), **(overrides or {}))


def restoration_env_factory(mode: str, delay_s: float, preset: str) -> Callable[[str], object]:
    """DDPG1's training environment by reward kind (`mode`: "ddpg" one delay, "ddpg_age" delays 0–1 s)."""
    from teleop.envs import RestorationEnv

    def factory(rw: str):
        return RestorationEnv(mode=mode, reward_kind=rw, delay_s=delay_s, kalman_preset=preset)

    return factory


def arbitration_env_factory(preset: str) -> Callable[[str], object]:
    """DDPG2's training environment by reward kind."""
    from teleop.envs import ArbitrationEnv

    def factory(rw: str):
        return ArbitrationEnv(reward_kind=rw, kalman_preset=preset)

    return factory


def arbitration_overrides(
    gamma: float | None = None, actor_hidden: tuple[int, ...] | None = None, noise: float | None = None
) -> dict:
    """DDPG2's departures from the paper's settings: ARB_OVERRIDES, then any given here; only the values
    that differ from the paper's are kept (they are recorded as `paper_settings_changed`)."""
    overrides = dict(ARB_OVERRIDES)
    for key, value in (("gamma", gamma), ("actor_hidden", actor_hidden), ("noise_variance", noise)):
        if value is not None:
            overrides[key] = value
    return {k: v for k, v in overrides.items() if getattr(PaperDdpgSettings(), k) != v}


def time_training(agent: str, steps: int | None = None, seed: int = 0, reward: str = "paper") -> dict:
    """One training run of `agent` ("ddpg1": restoration at one 0.5 s delay; "ddpg2": arbitration) with the
    environment and settings `teleop train` uses (default critic, the default scenario's facts), at
    `steps` (the paper's budget, 20 × 2000, by default). Nothing is saved: this is for `teleop bench`.

    Returns the wall time of SB3's `learn` and each step's wall time (ms p50 / p99, env step and gradient
    step together)."""
    delay_s, preset = _scenario_facts(None)
    if agent == "ddpg1":
        factory, settings = restoration_env_factory("ddpg", delay_s, preset), training_settings()
    elif agent == "ddpg2":
        factory, settings = (
            arbitration_env_factory(preset),
            training_settings(overrides=arbitration_overrides()),
        )
    else:
        raise ValueError(f"agent must be 'ddpg1' or 'ddpg2', got {agent!r}")
    steps = steps or settings.total_steps
    if steps < 2:
        raise ValueError(f"steps must be >= 2 (a step time needs two), got {steps}")
    step_ns: list[int] = []
    _, returns, wall_s = train_one(
        lambda: factory(reward), settings, steps, seed, f"bench/{agent}", step_ns, progress=False
    )
    dt_ms = np.diff(np.asarray(step_ns, dtype=np.int64)) * 1e-6
    return {
        "agent": agent,
        "steps": steps,
        "budget_steps": settings.total_steps,
        "steps_timed": len(step_ns),
        "wall_s": wall_s,
        "step_ms": {"p50": float(np.median(dt_ms)), "p99": float(np.percentile(dt_ms, 99))},
        "settings": settings_dict(settings),
        "episodes": len(returns),
    }


def _train_variants(
    name: str,
    kind: str,
    env_factory: Callable[[str], object],
    out: Path,
    steps: int,
    seed: int,
    rewards: tuple[str, ...],
    low: float,
    high: float,
    baselines: dict[str, Callable],
    extra_meta: dict,
    critic: str = "wide",
    overrides: dict | None = None,
    n_seeds: int = 1,
) -> dict:
    """Train one agent per reward (and per seed: `seed` … `seed + n_seeds − 1`), evaluate each on the held-out
    episodes and the baselines, ship the best as `<name>.npz`. `overrides` replace paper settings
    (an extension; recorded in the JSON)."""
    settings = training_settings(critic, overrides)
    results: dict[str, dict] = {}
    curves: dict[str, list[float]] = {}
    eval_env = env_factory("dense")
    for rw in rewards:
        runs = []
        for sd in range(seed, seed + n_seeds):
            model, returns, wall_s = train_one(
                lambda rw=rw: env_factory(rw), settings, steps, sd, f"{name}/{rw}/seed{sd}"
            )
            meta = {"kind": kind, "reward": rw, "seed": sd, "steps": steps} | extra_meta
            actor = export_actor(model, low, high, meta)
            rmse = evaluate(eval_env, actor)
            log.info("%s/%s seed %d: %.1f s, held-out RMSE %.2f mm", name, rw, sd, wall_s, rmse * 1e3)
            runs.append((rmse, sd, wall_s, returns, model, actor))
        rmse, sd, wall_s, returns, model, actor = min(runs, key=lambda r: r[0])
        model.save(out / f"{name}_{rw}.zip")
        save_actor(out / f"{name}_{rw}.npz", actor)
        results[rw] = {"wall_s": wall_s, "eval_rmse_m": rmse, "episodes": len(returns), "returns": returns}
        if n_seeds > 1:
            results[rw] |= {
                "seed": sd,
                "wall_s_all_seeds": sum(r[2] for r in runs),
                "eval_rmse_m_per_seed": {str(r[1]): r[0] for r in runs},
            }
        curves[rw] = returns
    best = min(results, key=lambda r: results[r]["eval_rmse_m"])
    (out / f"{name}.npz").write_bytes((out / f"{name}_{best}.npz").read_bytes())
    plot_curves(out / f"{name}_learning_curve.png", curves, f"{name} ({kind}): episode returns")
    base = {b: evaluate(eval_env, None, baseline=f) for b, f in baselines.items()}
    return {
        "kind": kind,
        "shipped": f"{name}.npz",
        "shipped_reward": best,
        "sha256": sha256_file(out / f"{name}.npz"),
        "steps": steps,
        "seed": seed,
        "n_seeds": n_seeds,
        "eval": {"episodes": EVAL_EPISODES, "seed0": EVAL_SEED, "baselines_rmse_m": base},
        "rewards": results,
        "settings": settings_dict(settings),
        "critic": critic,
        "paper_settings_changed": sorted(overrides or {}),
    } | extra_meta


def _write_meta(out: Path, entries: dict) -> None:
    path = out / "ddpg_training.json"
    meta = json.loads(path.read_text()) if path.is_file() else {}
    meta.update(entries)
    path.write_text(json.dumps(meta, indent=2) + "\n")


def _scenario_facts(path: str | None) -> tuple[float, str]:
    """The delay the paper's DDPG1 is trained for and the Kalman preset, from a scenario (or defaults)."""
    if path is None:
        return 0.5, "paper"
    from common.scenario import load_scenario

    s = load_scenario(path)
    return s.link.forward_delay_s, s.kalman.preset


def train_ddpg1(args: argparse.Namespace) -> int:
    """DDPG1: the paper's `ddpg` (one delay) and `ddpg_age` (delays 0–1 s), each with both rewards."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    delay_s, preset = _scenario_facts(args.scenario)
    paper_steps = args.steps or PaperDdpgSettings().total_steps
    modes = ("ddpg", "ddpg_age") if args.mode == "both" else (args.mode,)
    rewards = REWARDS if args.reward == "both" else (args.reward,)
    entries = {}
    for mode in modes:
        steps = paper_steps * (AGE_STEPS_FACTOR if mode == "ddpg_age" and not args.steps else 1)
        factory = restoration_env_factory(mode, delay_s, preset)

        def linear(env) -> np.ndarray:
            s, k = env.sig, env.k
            return np.array([s.X_d[k, 1] * s.age_s[k]])

        def quadratic(env) -> np.ndarray:
            s, k = env.sig, env.k
            return np.array([s.X_d[k, 1] * s.age_s[k] + 0.5 * s.X_d[k, 2] * s.age_s[k] ** 2])

        baselines = {"none": lambda env: np.zeros(1), "linear_extrapolation": linear}
        baselines["quadratic_extrapolation"] = quadratic
        extra = {"mode": mode, "kalman_preset": preset}
        if mode == "ddpg":
            extra["delay_s"] = delay_s
        entries[mode] = _train_variants(
            f"restoration_{mode}",
            mode,
            factory,
            out,
            steps,
            args.seed,
            rewards,
            -1.0,
            1.0,
            baselines,
            extra,
            args.critic,
        )
    _write_meta(out, entries)
    _print(entries)
    return 0


def train_ddpg2(args: argparse.Namespace) -> int:
    """DDPG2: the co-pilot weight, trained with weight_bounds [0, 1] (other bounds map without retraining)."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _, preset = _scenario_facts(args.scenario)
    steps = args.steps or PaperDdpgSettings().total_steps
    factory = arbitration_env_factory(preset)

    def fixed(w: float):
        return lambda env: np.array([2.0 * w - 1.0])

    def best_source(env) -> np.ndarray:
        s, k = env.sig, env.k
        better_c = abs(s.X_cpf[k, 0] - s.x_ref_m[k]) < abs(env._X_mf[k, 0] - s.x_ref_m[k])
        return np.array([1.0 if better_c else -1.0])

    def least_squares(env) -> np.ndarray:  # the per-step weight φ encodes (common.ddpg.arbitration_obs)
        s, k = env.sig, env.k
        phi = arbitration_obs(env._X_mf[k, 0], s.X_cpf[k, 0], s.x_ref_m[k])
        return np.tanh(phi).reshape(1)

    baselines = {"fixed_half": fixed(0.5), "master_only": fixed(0.0), "copilot_only": fixed(1.0)}
    baselines["best_source"] = best_source  # the better source at each step (knows the target)
    baselines["least_squares"] = least_squares
    rewards = REWARDS if args.reward == "both" else (args.reward,)
    hidden = tuple(args.actor_hidden) if args.actor_hidden is not None else None
    overrides = arbitration_overrides(args.gamma, hidden, args.noise)
    entries = {
        "arbitration": _train_variants(
            "arbitration_ddpg",
            "arbitration",
            factory,
            out,
            steps,
            args.seed,
            rewards,
            -1.0,
            1.0,
            baselines,
            {"mode": "ddpg", "kalman_preset": preset, "weight_bounds_trained": [0.0, 1.0]},
            args.critic,
            overrides,
            args.n_seeds or ARB_SEEDS,
        )
    }
    _write_meta(out, entries)
    _print(entries)
    return 0


HISTORY_EPISODES = 200  # training episodes of 2000 steps (the ddpg_age distribution), 400 000 samples
HISTORY_RIDGE = 1e-5
"""In scaled units. Chosen on development episodes (seeds 20000 + k, apart from the training seeds and the
evaluation episodes EVAL_SEED + k): 1e-6 and 1e-5 were within 1 % of each other with and without tick
jitter, 1e-4 8 % worse, 1e-3 45 %; 1e-5 halves the largest gain (101 → 51), so less noise is amplified."""
HISTORY_SAMPLE_JITTER_MAX_S = 1e-3
"""Training episodes draw the master's mean tick lateness uniformly in [0, this] (teleop.envs
EpisodeSpec.sample_jitter_s). A distributed `teleop up` on this 2-core machine measured the master's start
lateness p50 0.29 ms, p99 2.9 ms (exponential with a 0.6 ms mean: 0.42 / 2.8 ms). Fitted on exact ticks, the
predictor lost 2× on development episodes with 0.6 ms jitter (6.1 → 11.9 mm); fitted with it, 6.7 → 7.6."""


def history_dataset(env, seeds, sample_jitter_s=None) -> tuple[np.ndarray, np.ndarray]:
    """Features and targets (x_mc − x_d) of the env's episodes for `seeds` (common/history.py), each with
    its master tick lateness from `sample_jitter_s` (one per seed; None: exact ticks)."""
    from common.history import history_features

    F, y = [], []
    jitter = [0.0] * len(seeds) if sample_jitter_s is None else sample_jitter_s
    for sd, jit in zip(seeds, jitter, strict=True):
        env.reset(seed=int(sd), options={"sample_jitter_s": float(jit)})
        s = env.sig
        F.append(history_features(s.X_d[:, 0], s.x_d_lagged, s.X_d[:, 1], s.X_d[:, 2], s.age_s))
        y.append(s.X_mc[:, 0] - s.X_d[:, 0])
    return np.concatenate(F), np.concatenate(y)


def train_history(args: argparse.Namespace) -> int:
    """`history_lstsq`: ridge least squares on episodes of the `ddpg_age` environment (delays 0–1 s)."""
    from common.history import HistoryPredictor, fit_history_predictor
    from teleop.envs import RestorationEnv

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _, preset = _scenario_facts(args.scenario)
    env = RestorationEnv(mode="ddpg_age", reward_kind="dense", kalman_preset=preset)
    n_ep = args.episodes or HISTORY_EPISODES
    t0 = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    seeds = rng.choice(EVAL_SEED, size=n_ep, replace=False)  # distinct training seeds below EVAL_SEED
    F, y = history_dataset(env, seeds, rng.uniform(0.0, HISTORY_SAMPLE_JITTER_MAX_S, size=n_ep))
    t_data = time.perf_counter() - t0
    coef = fit_history_predictor(F, y, HISTORY_RIDGE)
    wall_s = time.perf_counter() - t0
    Ft, yt = history_dataset(env, [EVAL_SEED + k for k in range(EVAL_EPISODES)])  # evaluate()'s episodes
    pred = np.clip(Ft @ coef, -1.0, 1.0)
    meta = {"episodes": n_ep, "samples": len(y), "seed": args.seed, "ridge": HISTORY_RIDGE}
    meta |= {"sample_jitter_max_s": HISTORY_SAMPLE_JITTER_MAX_S}
    meta |= {
        "kalman_preset": preset,
        "env": "teleop/Restoration-v0, mode ddpg_age (delays 0-1 s, jitter, loss)",
    }
    pred_model = HistoryPredictor(coef=coef, meta=meta)
    pred_model.save(out / "restoration_history_lstsq.npz")
    rmse = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    entry = meta | {
        "shipped": "restoration_history_lstsq.npz",
        "sha256": sha256_file(out / "restoration_history_lstsq.npz"),
        "wall_s": wall_s,
        "simulate_s": t_data,
        "eval": {
            "episodes": EVAL_EPISODES,
            "seed0": EVAL_SEED,
            "rmse_m": rmse(pred - yt),
            "baselines_rmse_m": {"none": rmse(yt)},  # the DDPG1 table's held-out episodes: same none
        },
    }
    path = out / "history_training.json"
    path.write_text(json.dumps({"history_lstsq": entry}, indent=2) + "\n")
    print(
        f"history_lstsq: {n_ep} episodes ({len(y)} samples) fitted in {wall_s:.1f} s "
        f"(simulation {t_data:.1f} s); held-out RMSE {entry['eval']['rmse_m'] * 1e3:.2f} mm "
        f"(none {rmse(yt) * 1e3:.2f} mm)"
    )
    return 0


def _print(entries: dict) -> None:
    for name, e in entries.items():
        rw = ", ".join(
            f"{k}: {v['eval_rmse_m'] * 1e3:.2f} mm in {v['wall_s']:.0f} s" for k, v in e["rewards"].items()
        )
        base = ", ".join(f"{k} {v * 1e3:.2f} mm" for k, v in e["eval"]["baselines_rmse_m"].items())
        print(f"{name}: shipped {e['shipped']} ({e['shipped_reward']}); held-out RMSE {rw}; baselines {base}")


TRAINERS: dict[str, Callable[[argparse.Namespace], int]] = {"ddpg1": train_ddpg1, "ddpg2": train_ddpg2}
"""Agent name → trainer. Other engineers add theirs here (e.g. "force")."""
TRAINERS["force"] = force_eval.train_force_cli  # the IT2 force estimator (teleop/force_eval.py)
TRAINERS["history"] = train_history  # the least-squares history restoration (common/history.py)
EXTRA_ARGS: dict[str, Callable[[argparse.ArgumentParser], None]] = {}
"""Agent name → adds that agent's own flags to the `train` parser."""
EXTRA_ARGS["force"] = force_eval.add_train_args


def cmd_train(args: argparse.Namespace) -> int:
    if args.agent not in TRAINERS:
        print(f"teleop: unknown agent {args.agent!r}; expected one of {sorted(TRAINERS)}")
        return 2
    return TRAINERS[args.agent](args)


def register(subparsers) -> None:
    """Add `teleop train AGENT --out DIR [--scenario F] [--seed N] [--steps N]`."""
    tr = subparsers.add_parser("train", help="train an agent; writes model files into --out")
    tr.add_argument("agent", choices=sorted(TRAINERS))
    tr.add_argument("--out", required=True)
    tr.add_argument("--scenario", default=None, help="scenario whose delay and Kalman preset to train for")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--steps", type=int, default=None, help="total steps (default: 20 episodes × 2000)")
    tr.add_argument("--reward", choices=(*REWARDS, "both"), default="both")
    tr.add_argument("--mode", choices=("ddpg", "ddpg_age", "both"), default="both", help="ddpg1 only")
    tr.add_argument("--critic", choices=("wide", "paper"), default="wide", help="see common.ddpg")
    tr.add_argument("--gamma", type=float, default=None, help="ddpg2 only (default: ARB_OVERRIDES)")
    tr.add_argument("--noise", type=float, default=None, help="ddpg2 only: OU noise scale")
    tr.add_argument("--actor-hidden", type=int, nargs="+", default=None, help="ddpg2 only")
    tr.add_argument("--n-seeds", type=int, default=None, help="ddpg2 only: seeds per reward, best kept")
    tr.add_argument("--episodes", type=int, default=None, help="history only: training episodes (200)")
    for add in EXTRA_ARGS.values():
        add(tr)
    tr.set_defaults(func=cmd_train)
