"""Scenario loading: defaults, shipped files, and one-line errors naming the key."""

from pathlib import Path

import numpy as np
import pytest

from common.assembly import copilot_deadmen, copilot_operators, master_deadmen, master_operators
from common.operators import ReplayOperator, SyntheticOperator, write_csv
from common.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_warnings
from common.signals import SignalLog
from master_station.config import MasterConfig
from master_station.station import MasterStation

ROOT = Path(__file__).resolve().parent.parent


def test_defaults_match_design_table():
    s = scenario_from_dict({}, name="x")
    assert s.name == "x"
    assert s.duration_s == 20.0 and s.control_rate_hz == 100 and s.seed == 0 and s.warmup_s == 1.0
    assert s.task.shape == "circle" and s.task.radius_m == 0.10 and s.task.period_s == 10.0
    assert s.task.surface == "soft_silicon"
    assert (s.link.forward_delay_s, s.link.backward_delay_s) == (0.5, 0.5)
    assert (s.link.jitter_s, s.link.loss, s.link.retransmit_timeout_s, s.link.mode) == (0.0, 0.0, 0.2, "tcp")
    assert len(s.masters) == 2 and all(m.tremor_m == 1e-4 and not m.errors for m in s.masters)
    assert s.copilot.enabled and not s.copilot.attentive
    assert s.kalman.preset == "paper"
    assert s.arbitration.weight_bounds == (0.0, 1.0)
    assert s.arbitration.initial_copilot_weight == 0.5 and s.arbitration.fixed_copilot_weight == 0.5


@pytest.mark.parametrize("name", ["triple_pilot", "dual_pilot"])
def test_shipped_scenarios_load(name):
    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    assert s.name == name
    assert len(s.masters) == (2 if name == "triple_pilot" else 1)
    delay = 0.5 if name == "triple_pilot" else 0.0
    assert s.link.forward_delay_s == delay and s.link.backward_delay_s == delay


@pytest.mark.parametrize(
    "data, key",
    [
        ({"link": {"forward_delay_s": -0.1}}, "$.link.forward_delay_s"),
        ({"task": {"period_s": 0}}, "$.task.period_s"),
        ({"masters": []}, "$.masters"),
        ({"bogus": 1}, "bogus"),
        ({"link": {"jitter": 0.1}}, "jitter"),
        ({"task": {"radius_m": "big"}}, "$.task.radius_m"),
        ({"task": {"shape": "square"}}, "$.task.shape"),
        ({"link": {"loss": 1.0}}, "$.link.loss"),
        ({"control_rate_hz": 0}, "$.control_rate_hz"),
        (
            {"masters": [{"errors": [{"start_s": 1, "duration_s": 1, "amplitude_m": 0.1, "axis": "w"}]}]},
            "$.masters[0].errors[0].axis",
        ),
        ({"masters": [{"errors": [{"start_s": 1, "amplitude_m": 0.1}]}]}, "duration_s"),
        ({"arbitration": {"weight_bounds": [0.6, 0.4]}}, "$.arbitration.weight_bounds"),
        (
            {"arbitration": {"weight_bounds": [0.0, 0.5], "fixed_copilot_weight": 0.8}},
            "$.arbitration.fixed_copilot_weight",
        ),
        ({"duration_s": 1.0, "warmup_s": 2.0}, "$.warmup_s"),
        (
            {"safety": {"workspace_min_m": [1, 0, 0], "workspace_max_m": [0.5, 1, 1]}},
            "$.safety.workspace_min_m",
        ),
    ],
)
def test_bad_values_fail_naming_the_key(data, key):
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(data)
    msg = str(exc.value)
    assert key in msg
    assert "\n" not in msg


def test_file_errors_are_one_line_and_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[link]\nforward_delay_s = -1\n")
    with pytest.raises(ScenarioError, match=r"bad\.toml.*forward_delay_s"):
        load_scenario(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("duration_s = = 3\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(broken)
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "missing.toml")


def test_name_defaults_to_file_stem_and_resolved_dict_round_trips(tmp_path):
    f = tmp_path / "my_run.toml"
    f.write_text("duration_s = 6\n[[masters]]\nseed = 7\n")
    s = load_scenario(f)
    assert s.name == "my_run" and s.duration_s == 6.0 and len(s.masters) == 1
    assert s.master_seed(0) == 7
    again = scenario_from_dict(s.to_dict())
    assert again == s


def test_self_defeating_safety_settings_are_warned_about():
    """Valid but self-defeating: stale_after_s inside the delay, a watchdog within one retransmission."""
    assert scenario_warnings(scenario_from_dict({})) == []
    slow = scenario_from_dict({"link": {"forward_delay_s": 1.2}})
    assert [w for w in scenario_warnings(slow) if "stale_after_s" in w]
    lossy = scenario_from_dict({"link": {"loss": 0.01}})
    assert [w for w in scenario_warnings(lossy) if "watchdog_timeout_ms" in w]
    fine = scenario_from_dict({"link": {"loss": 0.01}, "safety": {"watchdog_timeout_ms": 300.0}})
    assert scenario_warnings(fine) == []


def test_replay_csv_and_disengaged_build_the_operators_and_deadmen(tmp_path):
    """`replay_csv` replaces the synthetic operator by the recording; `disengaged` windows release its
    deadman for [start_s, start_s + duration_s); the co-pilots share both."""
    rec = tmp_path / "rec.csv"
    t = np.arange(0.0, 4.01, 0.1)
    write_csv(rec, t, np.stack([0.5 + 0.01 * t, -0.02 * t, np.full_like(t, 0.2)], axis=1))
    f = tmp_path / "s.toml"
    f.write_text(
        f"""
[[masters]]
replay_csv = "{rec}"
disengaged = [{{ start_s = 1.0, duration_s = 0.5 }}]

[[masters]]
disengaged = [{{ start_s = 0.5, duration_s = 0.25 }}, {{ start_s = 2.0, duration_s = 1.0 }}]

[copilot]
n_operators = 2
replay_csv = "{rec}"
disengaged = [{{ start_s = 3.0, duration_s = 0.5 }}]
"""
    )
    s = load_scenario(f)
    m = master_operators(s)
    assert isinstance(m[0], ReplayOperator) and isinstance(m[1], SyntheticOperator)
    np.testing.assert_allclose(m[0].position_m(1.25), [0.5125, -0.025, 0.2], atol=1e-12)  # interpolated
    np.testing.assert_allclose(m[0].position_m(9.0), [0.54, -0.08, 0.2], atol=1e-12)  # held at the end
    c = copilot_operators(s)
    assert len(c) == 2 and all(isinstance(op, ReplayOperator) for op in c)
    np.testing.assert_allclose(c[1].position_m(2.05), [0.5205, -0.041, 0.2], atol=1e-12)

    def engaged(deadmen, times):
        return [[d.engaged(x) for x in times] for d in deadmen]

    times = [0.0, 0.49, 0.5, 0.74, 0.75, 0.99, 1.0, 1.49, 1.5, 1.99, 2.0, 2.99, 3.0, 3.49, 3.5]
    assert engaged(master_deadmen(s), times) == [
        [True, True, True, True, True, True, False, False, True, True, True, True, True, True, True],
        [True, True, False, False, True, True, True, True, True, True, False, False, True, True, True],
    ]
    assert engaged(copilot_deadmen(s), times) == 2 * [12 * [True] + [False, False, True]]
    cfg = MasterConfig.from_scenario(s)
    st = MasterStation(cfg, m, t0_ns=0, epoch=1, signals=SignalLog("m"), deadmen=master_deadmen(s))
    sent = []
    for k in range(350):  # the station drops each released master from the fusion
        st.step(k * 10_000_000, lambda _c, msg: sent.append(msg.n_operators))
    one = [50 <= k < 75 or 100 <= k < 150 or 200 <= k < 300 for k in range(350)]
    assert sent == [1 if o else 2 for o in one]
    plain = scenario_from_dict({})
    assert all(isinstance(op, SyntheticOperator) for op in master_operators(plain) + copilot_operators(plain))
    assert engaged(master_deadmen(plain) + copilot_deadmen(plain), times) == 3 * [15 * [True]]
