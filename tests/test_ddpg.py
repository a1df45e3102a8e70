"""DDPG pieces: rewards, weight mapping, numpy actor, model files, learned and unknown-target strategies."""

import numpy as np
import pytest

from common.control import (
    ArbitrationInput,
    LearnedArbitration,
    LearnedRestoration,
    UnknownTargetArbitration,
)
from common.ddpg import (
    LOGIT_CLIP,
    OBS_DIM,
    ActorParams,
    ModelError,
    actor_forward,
    arbitration_obs,
    dense_reward,
    load_actor,
    paper_reward,
    restoration_obs,
    save_actor,
    weight_from_action,
)


def actor(obs_dim: int, kind: str, seed: int = 0, low=-1.0, high=1.0) -> ActorParams:
    rng = np.random.default_rng(seed)
    return ActorParams(
        (rng.normal(size=(3, obs_dim)), rng.normal(size=(1, 3))),
        (rng.normal(size=3), rng.normal(size=1)),
        low,
        high,
        {"kind": kind},
    )


def test_paper_reward_uses_the_magnitude_and_dense_is_monotone():
    e = np.array([-0.5, -0.05, -0.005, 0.0, 0.005, 0.05, 0.5])
    assert paper_reward(e).tolist() == [-5.0, 2.0, 10.0, 10.0, 10.0, 2.0, -5.0]  # Eq. 12 with |X_e|
    d = dense_reward(np.abs(e))
    assert d[3] == 0.0 and dense_reward(0.02) == pytest.approx(-0.02)
    assert np.all(np.diff(dense_reward(np.linspace(0, 1, 11))) < 0)


def test_weight_mapping_spans_the_bounds_without_retraining():
    assert weight_from_action(np.array([-1.0, 0.0, 1.0]), (0.0, 1.0)).tolist() == [0.0, 0.5, 1.0]
    assert weight_from_action(np.array([-1.0, 0.0, 1.0]), (0.0, 0.5)).tolist() == [0.0, 0.25, 0.5]
    with pytest.raises(ValueError, match="weight_bounds"):
        weight_from_action(0.0, (0.6, 0.4))


def test_numpy_actor_matches_torch():
    torch = pytest.importorskip("torch")
    p = actor(2, "ddpg", seed=3, low=-0.5, high=2.0)
    obs = np.random.default_rng(1).normal(size=(5, 2))
    net = torch.nn.Sequential(
        torch.nn.Linear(2, 3), torch.nn.ReLU(), torch.nn.Linear(3, 1), torch.nn.Tanh()
    ).double()
    with torch.no_grad():
        for lin, W, b in zip((net[0], net[2]), p.weights, p.biases, strict=True):
            lin.weight.copy_(torch.tensor(W))
            lin.bias.copy_(torch.tensor(b))
        ref = net(torch.tensor(obs)).numpy()
    assert np.allclose(actor_forward(p, obs), -0.5 + (ref + 1) / 2 * 2.5)


def test_model_files_round_trip_and_fail_with_the_file_name(tmp_path):
    p = actor(3, "ddpg_age")
    save_actor(tmp_path / "a.npz", p)
    q = load_actor(tmp_path / "a.npz", kind="ddpg_age")
    assert all(np.array_equal(a, b) for a, b in zip(p.weights, q.weights, strict=True))
    with pytest.raises(ModelError, match="missing.npz"):
        load_actor(tmp_path / "missing.npz")
    with pytest.raises(ModelError, match=r"a\.npz.*'ddpg_age' agent, expected 'ddpg'"):
        load_actor(tmp_path / "a.npz", kind="ddpg")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ModelError, match="junk.npz"):
        load_actor(tmp_path / "junk.npz")


def test_learned_restoration_adds_the_actor_correction_to_position_only():
    p = actor(3, "ddpg_age", seed=5)
    r = LearnedRestoration(p, "ddpg_age")
    X_d = np.array([[0.5, 0.06, -0.03], [0.1, -0.02, 0.01], [0.2, 0.0, 0.0]])
    X_mf = r.restore(X_d, 0.51)
    a = actor_forward(p, restoration_obs("ddpg_age", X_d, 0.51))[:, 0]
    assert np.allclose(X_mf[:, 0], X_d[:, 0] + a) and np.array_equal(X_mf[:, 1:], X_d[:, 1:])
    with pytest.raises(ValueError, match="restoration mode"):
        LearnedRestoration(p, "quantum")


def _inp(e_m: float, e_c: float, acc_m=0.0, acc_c=0.0, ref=True) -> ArbitrationInput:
    X_mf = np.zeros((3, 3))
    X_cpf = np.zeros((3, 3))
    X_mf[:, 0], X_cpf[:, 0] = e_m, e_c
    X_mf[:, 2], X_cpf[:, 2] = acc_m, acc_c
    return ArbitrationInput(X_mf, X_cpf, np.zeros(3) if ref else None, 0.01)


def test_learned_arbitration_rate_limits_from_the_initial_weight_within_bounds():
    p = ActorParams((np.array([[1.0]]),), (np.array([10.0]),), -1.0, 1.0, {"kind": "arbitration"})
    arb = LearnedArbitration(p, (0.0, 0.5), 0.2, max_weight_rate_per_s=2.0)  # the actor says "co-pilot"
    w = [arb.weights(_inp(0.05, 0.0))[0] for _ in range(30)]
    assert w[0] == pytest.approx(0.22) and np.all(np.diff(w) <= 0.02 + 1e-12)
    assert w[-1] == pytest.approx(0.5)  # the upper bound, reached through the limiter
    with pytest.raises(ValueError, match="task target"):
        arb.weights(_inp(0.0, 0.0, ref=False))


def test_arbitration_obs_keeps_the_sign_the_least_squares_weight_needs():
    ref = np.zeros(4)
    e_m = np.array([0.004, -0.002, 0.03, 0.01])
    e_c = np.array([-0.002, 0.006, 0.01, 0.03])
    obs = arbitration_obs(e_m, e_c, ref)
    assert obs.shape == (4, 1) and np.all(np.abs(obs) <= LOGIT_CLIP + 1e-9)  # float rounding of atanh
    w = 0.5 * (np.tanh(obs[:, 0]) + 1.0)  # an actor with u = φ applies w_ls
    # target between the sources: the blend that zeroes the error; both on one side: the nearer source
    assert np.allclose(w[:2], [2 / 3, 0.25])
    assert w[2] == pytest.approx(1.0, abs=0.003) and w[3] == pytest.approx(0.0, abs=0.003)
    blended = w[:2] * e_c[:2] + (1 - w[:2]) * e_m[:2]
    assert np.allclose(blended, 0.0)
    same = arbitration_obs(np.array([0.01]), np.array([0.01]), np.zeros(1))
    assert same[0, 0] == 0.0  # sources agree: the weight does not matter (w_ls = ½)


def test_unknown_target_trusts_the_smoother_source_without_the_target():
    arb = UnknownTargetArbitration((0.0, 1.0), 0.5, max_weight_rate_per_s=2.0)
    for _ in range(200):  # master accelerating (an excursion), co-pilot smooth
        w = arb.weights(_inp(0.0, 0.0, acc_m=0.3, acc_c=0.04, ref=False))
    assert np.all(w > 0.9)
    for _ in range(800):
        w = arb.weights(_inp(0.0, 0.0, acc_m=0.04, acc_c=0.04, ref=False))
    assert np.allclose(w, 0.5, atol=0.01)


def test_report_writes_its_section_and_leaves_the_others(tmp_path):
    """`teleop report` on a tiny configuration (3 s runs, one seed, one delay)."""
    from teleop.cli import main

    docs = tmp_path / "docs"
    docs.mkdir()
    other = "<!-- BEGIN force -->\nforce table\n<!-- END force -->"
    (docs / "results.md").write_text(f"# Results\n\n{other}\n")
    argv = ["report", "--out", str(tmp_path / "runs"), "--docs", str(docs), "--seeds", "1", "--duration", "3"]
    argv += ["--sections", "learning"]  # the evaluation sets' sections: tests/test_*_eval.py
    assert main(argv + ["--curve-seeds", "1", "--general-seeds", "1", "--delays", "0.5"]) == 0
    text = (docs / "results.md").read_text()
    assert other in text and text.count("<!-- BEGIN learning -->") == 1
    assert "### Triple pilot" in text and "### Generalisation" in text and "µs p99" in text
    assert "consensus (never reads the target)" in text and "observes the closed-form weight" in text
    assert (docs / "figures" / "restoration_vs_delay.png").stat().st_size > 1000
    assert (docs / "figures" / "triple_pilot_weight.png").is_file()
    assert (tmp_path / "runs" / "triple_ddpg" / "seed0" / "profile_arbitration.png").is_file()


def test_live_row_paths_equal_the_array_paths() -> None:
    """The slave's per-tick Python-float observations and actor give the array versions' numbers."""
    from common.ddpg import actor_forward_rows, arbitration_obs_rows, restoration_obs_rows
    from slave_station.config import model_path

    rng = np.random.default_rng(3)
    for _ in range(200):
        X = rng.normal(0.0, [0.3, 0.2, 1.5], (3, 3))
        X[rng.random(3) < 0.1, 1] = 40.0  # beyond the feature clip
        age = float(rng.uniform(0.0, 1.2))
        for mode in ("ddpg", "ddpg_age"):
            np.testing.assert_allclose(
                restoration_obs_rows(mode, X.tolist(), age), restoration_obs(mode, X, age), rtol=1e-15, atol=0
            )
        m, c, r = X[:, 0], X[:, 0] + rng.normal(0, 0.01, 3), X[:, 0] + rng.normal(0, 0.01, 3)
        c[0] = m[0] + 1e-7  # sources closer than LS_MIN_GAP_M
        np.testing.assert_allclose(
            arbitration_obs_rows(m.tolist(), c.tolist(), r.tolist()),
            arbitration_obs(m, c, r),
            rtol=1e-12,
            atol=1e-15,
        )
    for kind in ("ddpg", "ddpg_age", "arbitration"):
        p = load_actor(model_path(None, kind), kind=kind)
        obs = rng.normal(0.0, 1.0, (5, p.obs_dim))
        np.testing.assert_allclose(
            actor_forward_rows(p, obs.tolist()), actor_forward(p, obs)[:, 0], rtol=1e-12, atol=1e-15
        )


def test_an_arbitration_actor_must_act_in_tanh_units(tmp_path):
    """The slave maps u ∈ [−1, 1] onto weight_bounds itself; an actor saved with [0, 1] would silently give
    weights in the upper half of the bounds."""
    save_actor(tmp_path / "a.npz", actor(OBS_DIM["arbitration"], "arbitration", low=0.0, high=1.0))
    with pytest.raises(ModelError, match=r"must act in \[-1, 1\], got \[0.0, 1.0\]"):
        load_actor(tmp_path / "a.npz", kind="arbitration")
    save_actor(tmp_path / "b.npz", actor(OBS_DIM["arbitration"], "arbitration"))
    assert load_actor(tmp_path / "b.npz", kind="arbitration").low == -1.0
