"""Gymnasium environments of the DDPG agents: API, the slave's view of the link, a short training run."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import teleop.envs  # noqa: F401  (registers the ids)
from common.ddpg import OBS_DIM, PaperDdpgSettings, actor_forward, load_actor, restoration_obs, save_actor
from slave_station.config import SlaveConfig, make_arbitration, make_restoration
from teleop.envs import ArbitrationEnv, EpisodeSpec, RestorationEnv, simulate_episode


@pytest.mark.parametrize(
    "env_id, kwargs",
    [
        ("teleop/Restoration-v0", {"mode": "ddpg"}),
        ("teleop/Restoration-v0", {"mode": "ddpg_age"}),
        ("teleop/Arbitration-v0", {}),
    ],
)
def test_registered_envs_pass_the_gymnasium_checker(env_id, kwargs):
    env = gym.make(env_id, episode_steps=50, **kwargs)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == env.observation_space.shape and info["axis"] in ("x", "y")
    n = 0
    while True:
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        n += 1
        assert np.isfinite(r) and np.isfinite(info["error_m"])
        if term or trunc:
            break
    assert n == 50 and trunc and not term


def test_episodes_are_seeded_and_varied():
    env = RestorationEnv(mode="ddpg_age", episode_steps=20)
    a, _ = env.reset(seed=7)
    spec_a = env.spec_now
    b, _ = env.reset(seed=7)
    assert np.array_equal(a, b) and env.spec_now == spec_a
    specs = []
    for s in range(8):
        env.reset(seed=s)
        specs.append(env.spec_now)
    assert len({(p.shape, round(p.radius_m, 6), round(p.delay_s, 6)) for p in specs}) == 8
    assert all(0.0 <= p.delay_s <= 1.0 for p in specs)


def test_slave_view_matches_the_link_semantics():
    """A message sent at tick k under 0.5 s delay is consumed at tick k + 51 with a measured age of 0.51 s."""
    sig = simulate_episode(EpisodeSpec(delay_s=0.5), 300)
    assert np.allclose(sig.age_s, 0.51)
    full = simulate_episode(EpisodeSpec(delay_s=0.0), 300)  # same operators and filter, no delay
    assert np.allclose(full.age_s, 0.01)
    # X_d lags X_mc by the age: the received state equals the fused state 51 ticks earlier
    assert np.allclose(sig.X_d[51:], sig.X_mc[:-51])


def test_a_short_training_run_saves_actors_that_load_and_act_within_bounds(tmp_path):
    from teleop.train import export_actor, train_one

    settings = PaperDdpgSettings()
    for kind, make, low, high in (
        ("ddpg", lambda: RestorationEnv(mode="ddpg", reward_kind="paper", episode_steps=100), -1, 1),
        ("ddpg_age", lambda: RestorationEnv(mode="ddpg_age", reward_kind="dense", episode_steps=100), -1, 1),
        ("arbitration", lambda: ArbitrationEnv(reward_kind="paper", episode_steps=100), -1, 1),
    ):
        model, returns, _ = train_one(make, settings, 300, seed=0, label=kind)
        assert len(returns) == 3  # three episodes of 100 steps
        path = tmp_path / f"{kind}.npz"
        save_actor(path, export_actor(model, low, high, {"kind": kind}))
        p = load_actor(path, kind=kind)
        assert p.obs_dim == OBS_DIM[kind] and [w.shape[0] for w in p.weights] == [3, 1]
        # The exported numpy actor acts as the trained SB3 policy does (its action space is [-1, 1]).
        space = make().observation_space
        space.seed(1)
        obs = np.stack([space.sample() for _ in range(64)])
        sb3_action, _ = model.predict(obs, deterministic=True)
        assert np.allclose(actor_forward(p, obs.astype(np.float64)), sb3_action, atol=1e-5)
    X = np.random.default_rng(0).normal(scale=0.1, size=(50, 3, 3))
    rest = make_restoration(
        SlaveConfig(restoration="ddpg_age", restoration_model=str(tmp_path / "ddpg_age.npz"))
    )
    p_age = load_actor(tmp_path / "ddpg_age.npz", kind="ddpg_age")
    for Xk in X:  # the station's factory loads that file: x_mf = x_d + the actor's correction
        a = actor_forward(p_age, restoration_obs("ddpg_age", Xk, 0.5))[:, 0]
        assert np.allclose(rest.restore(Xk, 0.5)[:, 0], Xk[:, 0] + a, atol=1e-12)
    arb = make_arbitration(
        SlaveConfig(
            arbitration="ddpg", arbitration_model=str(tmp_path / "arbitration.npz"), weight_bounds=(0, 0.5)
        )
    )
    from common.control import ArbitrationInput

    for Xk in X:  # the factory passes weight_bounds on (the limiter starts at 0.5 and the actor may want 1)
        w = arb.weights(ArbitrationInput(Xk, -Xk, np.zeros(3), 0.01))
        assert np.all((w >= 0.0) & (w <= 0.5))


def test_train_ddpg2_command_keeps_the_best_seed_and_records_the_changed_settings(tmp_path):
    import json

    from teleop.cli import main

    out = tmp_path / "models"
    argv = ["train", "ddpg2", "--out", str(out), "--steps", "200", "--reward", "dense", "--n-seeds", "2"]
    assert main(argv) == 0
    e = json.loads((out / "ddpg_training.json").read_text())["arbitration"]
    per_seed = e["rewards"]["dense"]["eval_rmse_m_per_seed"]
    assert sorted(per_seed) == ["0", "1"] and e["rewards"]["dense"]["eval_rmse_m"] == min(per_seed.values())
    assert e["settings"]["gamma"] == 0.0 and e["paper_settings_changed"] == ["gamma", "noise_variance"]
    assert "least_squares" in e["eval"]["baselines_rmse_m"]
    assert load_actor(out / "arbitration_ddpg.npz", kind="arbitration").obs_dim == OBS_DIM["arbitration"]
