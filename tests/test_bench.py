"""Benchmark plumbing (the figures themselves come from `teleop bench`, never from timed tests)."""

import tomllib

import numpy as np

from common.scenario import load_scenario
from teleop.bench import _scenario_file, _toml, bench_transport, pct


def test_pct():
    assert pct([]) == {"p50": None, "p99": None, "n": 0}
    r = pct(np.arange(101), 2.0)
    assert r["p50"] == 100.0 and r["n"] == 101


def test_scaled_scenarios_are_valid(tmp_path):
    f = _scenario_file(tmp_path, 1000.0, n_masters=8, n_copilots=4)
    s = load_scenario(f)
    assert s.control_rate_hz == 1000 and len(s.masters) == 8 and s.copilot.n_operators == 4
    assert len({s.master_seed(k) for k in range(8)}) == 8
    data = {"a": 1, "t": {"x": [1.0, 2.0], "s": "q"}, "masters": [{"seed": 1, "errors": [{"start_s": 1.0}]}]}
    assert tomllib.loads(_toml(data)) == data


def test_transport_bench_measures_both_paths():
    r = bench_transport(200.0, 1.5)
    assert r["raw_us"]["n"] > 50 and r["ours_us"]["n"] > 50  # interleaved 0.5 s blocks of each
    assert 0 < r["raw_us"]["p50"] < 50_000 and 0 < r["ours_us"]["p50"] < 50_000


def test_delayed_transport_splits_into_transport_and_release_lateness():
    r = bench_transport(200.0, 1.5, delay_s=0.05)
    tr, late, ours = r["ours_transport_us"], r["ours_release_late_us"], r["ours_us"]
    assert tr["n"] == late["n"] == ours["n"] > 50  # every message released, paired with its arrival
    assert 0 < tr["p50"] < 50_000 and late["p50"] < 50_000
    assert late["min"] >= 0.0  # the link never hands a message over before arrival + delay


def test_training_is_timed_per_step_with_the_settings_teleop_train_uses():
    from common.ddpg import PaperDdpgSettings
    from teleop.train import ARB_OVERRIDES, time_training

    paper = PaperDdpgSettings()
    for agent in ("ddpg1", "ddpg2"):
        r = time_training(agent, steps=250)
        assert r["steps"] == r["steps_timed"] == 250 and r["budget_steps"] == paper.total_steps
        assert 0.0 < r["step_ms"]["p50"] <= r["step_ms"]["p99"] and r["wall_s"] > 0.0
        assert r["settings"]["batch_size"] == paper.batch_size
        expected_gamma = ARB_OVERRIDES["gamma"] if agent == "ddpg2" else paper.gamma
        assert r["settings"]["gamma"] == expected_gamma


def test_steps_alone_are_timed_per_station(tmp_path):
    from teleop.bench import bench_steps_alone

    r = bench_steps_alone(_scenario_file(tmp_path, 1000.0), 0.5)
    assert set(r) == {"master", "copilot", "slave"}
    for role, v in r.items():
        assert 0 < v["step_cpu_us_p50"] <= v["step_cpu_us_p99"], role
        assert 0 < v["step_us_p50"] <= v["step_us_p99"], role
