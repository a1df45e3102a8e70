"""Restoration on the shipped run and on recorded human motion; recordings and targets in scenarios."""

from __future__ import annotations

import json

import msgspec
import numpy as np
import pytest

from common.provenance import REPO_ROOT
from common.scenario import ScenarioError, check_recordings, load_scenario, scenario_from_dict
from common.scored_blend import VEL_WINDOW_S
from common.signals import read_signals
from teleop.cli import write_metrics
from teleop.human_motion import OUT_DIR, read_ts, recordings
from teleop.offline import run_offline
from teleop.report import variant
from teleop.restoration_eval import human_scenario

SCENARIOS = REPO_ROOT / "scenarios"

# none and linear extrapolation on triple_pilot.toml as shipped, as computed before issue 20 (5e7ff1e..)
PINNED_NONE_M = 0.02391601633073534
PINNED_LINEAR_M = 0.01840621960757958


@pytest.fixture(scope="module")
def triple_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("triple")
    run_offline(load_scenario(SCENARIOS / "triple_pilot.toml"), out, rerun=False)
    return out, write_metrics(out)


def test_baselines_stay_put_on_triple_pilot(triple_run):
    _, m = triple_run
    b = m["baselines"]["restored_vs_master_fused_x"]
    assert b["none"] == pytest.approx(PINNED_NONE_M, rel=1e-9)
    assert b["linear_extrapolation"] == pytest.approx(PINNED_LINEAR_M, rel=1e-9)


def test_the_shipped_restoration_meets_its_bounds_on_triple_pilot(triple_run):
    _, m = triple_run
    assert m["provenance"]["restoration"] == "scored_blend"
    r = m["rmse_x"]["restored_vs_master_fused"]
    b, p = m["baselines"]["restored_vs_master_fused_x"], m["baselines"]["restored_vs_master_fused_peak_x"]
    assert r <= 0.5 * b["none"] and r <= b["linear_extrapolation"]
    assert m["peak_abs_x"]["restored_vs_master_fused"] <= p["none"]
    assert m["peak_abs_x"]["delayed_vs_master_fused"] == pytest.approx(p["none"])


def test_the_pid_feed_forward_is_the_motion_of_x_mf(triple_run):
    """The velocity the slave hands the PID (X_sc's, here X_mf's through the blend) is the backward
    difference of the restored position; every change of predictor stays within max_ee_speed·dt."""
    out, m = triple_run
    slave = read_signals(out)["slave"]
    t, X = slave.get("restored")
    X = X.reshape(len(t), 3, 3)
    k = int(round(VEL_WINDOW_S / 0.01))
    dt = (t[k:] - t[:-k]) * 1e-9
    steady = np.abs(dt - k * 0.01) < 1e-9  # every tick of the window restored (no hold inside it)
    fd = (X[k:, :, 0] - X[:-k, :, 0]) / dt[:, None]
    assert steady.mean() > 0.9
    np.testing.assert_allclose(X[k:, :, 1][steady], fd[steady], rtol=0, atol=1e-9)
    _, sw = slave.get("restoration_switch_m")
    s = load_scenario(SCENARIOS / "triple_pilot.toml")
    assert sw.max() <= s.safety.max_ee_speed_m_s * s.control_dt_s + 1e-12


def test_a_recorded_human_replays_against_its_own_path(tmp_path):
    csv = recordings("validation", OUT_DIR)[0]
    s = variant(human_scenario(csv, "human"), duration_s=8.0)
    run_offline(s, tmp_path, rerun=False)
    m = write_metrics(tmp_path)
    assert m["has_target"] is True and m["rmse_x"]["final_vs_ref"] is not None
    b = m["baselines"]["restored_vs_master_fused_x"]
    assert m["rmse_x"]["restored_vs_master_fused"] < b["none"]


def test_a_task_without_a_target_writes_null_target_figures(tmp_path):
    csv = recordings("validation", OUT_DIR)[0]
    d = msgspec.to_builtins(variant(human_scenario(csv, "free"), duration_s=3.0))
    d["task"] |= {"shape": "none", "path_csv": None}
    s = scenario_from_dict(d)
    run_offline(s, tmp_path, rerun=False)
    m = write_metrics(tmp_path)
    assert m["has_target"] is False
    assert m["rmse_x"]["final_vs_ref"] is None and m["peak_abs_x"]["final_vs_ref"] is None
    assert m["rmse_x"]["restored_vs_master_fused"] is not None


def _one_master(tmp_path, master: dict, duration_s: float = 5.0, task: dict | None = None) -> dict:
    d = {"duration_s": duration_s, "masters": [master], "copilot": {"enabled": False}}
    d["arbitration"] = {"mode": "master_only"}
    if task is not None:
        d["task"] = task
    return d


def _csv(tmp_path, name: str, rows: list[tuple[float, float]]) -> str:
    p = tmp_path / f"{name}.csv"
    p.write_text("t_s,x_m,y_m,z_m\n" + "".join(f"{t},{x},0,0.2\n" for t, x in rows))
    return str(p)


@pytest.mark.parametrize(
    ("master", "says"),
    [
        ({"replay_csv": "nowhere/missing.csv"}, "$.masters[0].replay_csv: recording not found"),
        ({"replay_csv": "BAD_TIMES"}, "times must strictly increase"),
        ({"replay_csv": "SHORT"}, "$.masters[0].replay_csv: the recording covers 0–2 s, the run 0–5 s"),
        ({"replay_csv": "OK", "tremor_m": 1e-4}, "$.masters[0].tremor_m: conflicts with replay_csv"),
        ({"replay_csv": "OK", "lag_s": 0.1}, "$.masters[0].lag_s: conflicts with replay_csv"),
        (
            {"replay_csv": "OK", "errors": [{"start_s": 1, "duration_s": 1, "amplitude_m": 0.01}]},
            "$.masters[0].errors: conflicts with replay_csv",
        ),
    ],
)
def test_replay_input_errors_are_one_line_naming_the_key(tmp_path, master, says):
    files = {
        "BAD_TIMES": _csv(tmp_path, "bad", [(0.0, 0.5), (1.0, 0.5), (1.0, 0.6), (6.0, 0.6)]),
        "SHORT": _csv(tmp_path, "short", [(0.0, 0.5), (2.0, 0.5)]),
        "OK": _csv(tmp_path, "ok", [(0.0, 0.5), (6.0, 0.5)]),
    }
    master = master | {"replay_csv": files.get(master["replay_csv"], master["replay_csv"])}
    with pytest.raises(ScenarioError) as exc:
        check_recordings(scenario_from_dict(_one_master(tmp_path, master)))
    assert "\n" not in str(exc.value) and says in str(exc.value)


@pytest.mark.parametrize(
    ("task", "says"),
    [
        ({"shape": "recorded"}, '$.task.path_csv: shape "recorded" needs path_csv'),
        ({"shape": "circle", "path_csv": "x.csv"}, '$.task.path_csv: only shape "recorded" takes a path'),
    ],
)
def test_task_target_settings_are_checked(tmp_path, task, says):
    with pytest.raises(ScenarioError, match="^" + __import__("re").escape(says)):
        scenario_from_dict(_one_master(tmp_path, {}, task=task))


def test_no_target_leaves_synthetic_operators_nothing_to_draw(tmp_path):
    with pytest.raises(ScenarioError, match=r'^\$\.task\.shape: "none" leaves synthetic operators'):
        scenario_from_dict(_one_master(tmp_path, {}, task={"shape": "none"}))


def test_the_human_motion_parts_are_disjoint_and_from_the_train_split(tmp_path):
    splits = json.loads((OUT_DIR / "splits.json").read_text())
    tune = [i for c in splits["parts"]["tune"] for i in c["series"]]
    val = [i for c in splits["parts"]["validation"] for i in c["series"]]
    assert not set(tune) & set(val) and len(set(tune + val)) == len(tune + val)
    assert "TRAIN" in splits["source"]
    assert (OUT_DIR / "README.md").read_text().count("TEST split was never read") == 1
    test_file = tmp_path / "GunPoint_TEST.ts"
    test_file.write_text("@data\n1,2:1\n")
    with pytest.raises(ValueError, match="TEST split"):
        read_ts(test_file)
