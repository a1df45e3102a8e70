"""The system as real processes: `teleop up` of a short triple-pilot run, and the same run offline.

One distributed run (router + three station processes over Zenoh) is shared by the tests of this module.
Timing checks are functional with generous bounds; speed goals live in `teleop bench`.
"""

import json
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from common.zenoh_net import free_tcp_endpoint

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "triple_pilot.toml"
DURATION_S = 6.0


def teleop(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "teleop.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


@pytest.fixture(scope="module")
def up_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("up") / "run"
    res = teleop(
        "up",
        str(SCENARIO),
        "--out",
        str(out),
        "--duration",
        str(DURATION_S),
        "--router",
        free_tcp_endpoint(),
        "--run-id",
        "itest",
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return out


@pytest.fixture(scope="module")
def offline_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("offline") / "run"
    res = teleop("experiment", str(SCENARIO), "--out", str(out), "--duration", str(DURATION_S))
    assert res.returncode == 0, res.stdout + res.stderr
    return out


def metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


def test_up_measures_the_injected_delay(up_run):
    d = metrics(up_run)["delay"]
    assert d["configured_forward_s"] == 0.5 and d["configured_backward_s"] == 0.5
    assert abs(d["measured_forward_s_p50"] - 0.5) <= 0.005, d
    assert abs(d["measured_backward_s_p50"] - 0.5) <= 0.005, d
    assert d["measured_forward_s_p99"] < 0.55 and d["measured_backward_s_p99"] < 0.55, d


def test_up_end_effector_tracks_the_final_command(up_run):
    m = metrics(up_run)
    assert m["mode"] == "distributed"
    assert m["rmse_3d"]["slave_ee_vs_final"] <= 0.010, m["rmse_3d"]
    assert m["rmse_x"]["slave_ee_vs_final"] <= 0.010


def test_up_every_station_held_its_rate(up_run):
    loop = metrics(up_run)["loop"]
    assert set(loop) == {"master", "copilot", "slave"}
    for name, lp in loop.items():
        assert 90.0 <= lp["rate_hz"] <= 101.0, (name, lp)
        assert lp["overrun_ratio"] <= 0.2, (name, lp)  # generous: 4 processes on 2 cores
        assert lp["realtime_priority"] == 0 and not lp["low_latency_idle"]  # both from 500 Hz up only


def test_up_metrics_have_the_contract_keys(up_run):
    m = metrics(up_run)
    for key in (
        "scenario",
        "mode",
        "duration_s",
        "steps",
        "provenance",
        "delay",
        "rmse_x",
        "rmse_3d",
        "baselines",
        "force",
        "weights",
        "loop",
        "rejected",
    ):
        assert key in m
    for k in (
        "master_1_vs_ref",
        "master_2_vs_ref",
        "master_fused_vs_ref",
        "copilot_vs_ref",
        "delayed_vs_master_fused",
        "restored_vs_master_fused",
        "final_vs_ref",
        "slave_ee_vs_final",
    ):
        assert isinstance(m["rmse_x"][k], float) and isinstance(m["rmse_3d"][k], float), k
    b = m["baselines"]
    assert set(b["final_vs_ref_x"]) == {
        "fixed_half",
        "master_only",
        "copilot_only",
        "oracle",
        "oracle_per_step",
    }
    assert b["final_vs_ref_x"]["oracle_per_step"] <= b["final_vs_ref_x"]["oracle"] + 1e-12
    assert set(b["restored_vs_master_fused_x"]) == {"none", "linear_extrapolation", "quadratic_extrapolation"}
    assert m["force"]["source"] == "estimator"
    assert m["provenance"]["kalman_preset"] == "paper" and m["provenance"]["models"]
    assert m["rejected"] == {}
    # the link delays what the slave sees: restoring from it must beat using it raw
    assert m["rmse_x"]["restored_vs_master_fused"] < m["rmse_x"]["delayed_vs_master_fused"]


def test_up_recording_verifies(up_run):
    from common.rerun_log import verify_recording

    rec = up_run / "recording.rrd"
    assert rec.exists() and rec.stat().st_size > 10_000
    verify_recording(rec)
    for role in ("master", "copilot", "slave"):  # each station's Rerun worker, measured while it ran
        meta = json.loads((up_run / "signals" / f"{role}.json").read_text())["meta"]
        rss = meta.get("rerun_worker_peak_rss_mb")
        assert isinstance(rss, float), (role, rss)
        assert 20.0 < rss < 4000.0, role


def test_metrics_command_reproduces_metrics_json(up_run, tmp_path):
    before = metrics(up_run)
    (up_run / "metrics.json").unlink()
    res = teleop("metrics", str(up_run))
    assert res.returncode == 0, res.stderr
    assert metrics(up_run) == before


def test_offline_and_distributed_agree(up_run, offline_run):
    """Same scenario both ways: RMSEs within max(2 mm, 25 %) of each other.

    They differ by the distributed run's real scheduling (operators sampled a few ms off the grid, ticks
    late or skipped) and the real network's ~0.3 ms; the maths is the same code.
    """
    up, off = metrics(up_run), metrics(offline_run)
    assert off["mode"] == "offline"
    assert off["delay"]["measured_forward_s_p50"] == pytest.approx(0.5, abs=1e-9)
    for key in (
        "master_fused_vs_ref",
        "copilot_vs_ref",
        "delayed_vs_master_fused",
        "restored_vs_master_fused",
        "final_vs_ref",
    ):
        a, b = up["rmse_x"][key], off["rmse_x"][key]
        assert abs(a - b) <= max(0.002, 0.25 * b), (key, a, b)
    assert up["steps"] >= 0.9 * off["steps"]


def test_offline_is_deterministic(offline_run, tmp_path):
    res = teleop(
        "experiment",
        str(SCENARIO),
        "--out",
        str(tmp_path / "again"),
        "--duration",
        str(DURATION_S),
        "--no-rerun",
    )
    assert res.returncode == 0, res.stderr
    a, b = metrics(offline_run), metrics(tmp_path / "again")
    assert a["rmse_x"] == b["rmse_x"] and a["rmse_3d"] == b["rmse_3d"] and a["baselines"] == b["baselines"]


def test_bad_scenario_fails_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[link]\nforward_delay_s = -1\n")
    res = teleop("up", str(bad), "--out", str(tmp_path / "x"))
    assert res.returncode != 0
    assert "forward_delay_s" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_experiment_bad_duration_and_unmeasurable_run_fail_with_one_line(tmp_path):
    """A --duration inside the warm-up, and a run whose every command was stale (a 1.2 s delay against
    stale_after_s = 1 s), each end in one line naming the reason, not a traceback."""
    res = teleop("experiment", str(SCENARIO), "--duration", "0.5", "--out", str(tmp_path / "a"), "--no-rerun")
    assert res.returncode == 2 and res.stderr.strip().splitlines()[-1].startswith("teleop: duration 0.5")
    assert "Traceback" not in res.stderr
    slow = tmp_path / "slow.toml"
    slow.write_text(SCENARIO.read_text().replace("forward_delay_s = 0.5", "forward_delay_s = 1.2"))
    res = teleop(
        "experiment", str(slow), "--duration", "3", "--out", str(tmp_path / "b"), "--no-rerun", "--no-plots"
    )
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert "never executed a master command" in res.stderr and "stale=" in res.stderr


def test_up_fails_with_one_line_when_the_run_cannot_be_measured(tmp_path, monkeypatch, capsys):
    """`teleop up` whose stations ran but never executed a master command (every command stale: a 1.2 s
    delay against stale_after_s = 1 s) ends in one line naming the rejections and exit code 1. The launch
    is replaced by the offline runner writing the same run files (what a launch leaves, without processes)."""
    import teleop.launcher
    from common.scenario import load_scenario
    from teleop.cli import main
    from teleop.offline import run_offline

    def launch_offline(scenario, out, *, duration_s, **_):
        s = msgspec.structs.replace(load_scenario(scenario), duration_s=duration_s)
        run_offline(s, out, rerun=False)

    monkeypatch.setattr(teleop.launcher, "launch", launch_offline)
    slow = tmp_path / "slow.toml"
    slow.write_text(SCENARIO.read_text().replace("forward_delay_s = 0.5", "forward_delay_s = 1.2"))
    assert main(["up", str(slow), "--duration", "3", "--out", str(tmp_path / "run")]) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("teleop:")]
    assert len(err) == 1 and err[0].startswith("teleop: cannot compute metrics for")
    assert "never executed a master command" in err[0] and "stale=" in err[0]


def test_up_stations_report_their_time_to_readiness(up_run):
    """Each station records how long it took from exec to its liveliness token (teleop bench reports it;
    its 2 s goal is a bench figure, not a test bound)."""
    import msgspec

    for role in ("master", "copilot", "slave"):
        meta = msgspec.json.decode((up_run / "signals" / f"{role}.json").read_bytes())["meta"]
        ready_s = meta["ready_after_exec_s"]
        assert isinstance(ready_s, float) and 0.0 < ready_s < 120.0, (role, ready_s)
