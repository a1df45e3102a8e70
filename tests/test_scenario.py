"""Scenario loading: defaults, shipped files, and one-line errors naming the key."""

from pathlib import Path

import pytest

from common.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_warnings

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
