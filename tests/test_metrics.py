"""Metrics maths on synthetic signals with known answers."""

from pathlib import Path

import msgspec
import numpy as np
import pytest

from common.metrics import force_errors, on_grid, oracle_blend, oracle_weights, rmse_3d, rmse_x, zoh

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def test_zoh_holds_the_last_sample():
    t = np.array([10, 20, 30])
    v = np.array([[1.0], [2.0], [3.0]])
    out = zoh(t, v, np.array([5, 10, 15, 29, 30, 99]))
    assert np.isnan(out[0, 0])
    assert out[1:, 0].tolist() == [1.0, 1.0, 2.0, 3.0, 3.0]


def test_rmse():
    a = np.zeros((4, 3))
    b = np.array([[3.0, 4.0, 0.0]] * 4)
    assert rmse_x(a, b) == 3.0
    assert rmse_3d(a, b) == 5.0


def test_oracle_blend_finds_the_best_weight():
    t = np.arange(100) * 10_000_000  # 1 s at 100 Hz
    r = np.sin(np.linspace(0, 3, 100))
    m = r + 0.1  # master off by +0.1
    c = r - 0.3  # co-pilot off by −0.3 → w = 0.25 is exact
    out = oracle_blend(t, m, c, r, 0.0, 1.0, 0.5)
    assert np.allclose(out, r)
    clipped = oracle_blend(t, m, c, r, 0.0, 0.1, 0.5)  # bound 0.1: best is the bound
    assert np.allclose(clipped, 0.1 * c + 0.9 * m)
    per_step = oracle_blend(t, m, c, r, 0.0, 1.0, None)
    assert np.allclose(per_step, r)


def test_oracle_weight_is_per_window():
    """Best weight 0.25 in the first 0.5 s, 0.5 in the second: the windowed oracle is exact, one weight
    for the whole second is not. By hand, with d = c − m = −0.4 throughout: the global weight is
    Σ d (r − m) / Σ d² = (50·0.04 + 50·0.08) / (100·0.16) = 0.375, leaving errors 0.1 − 0.15 = −0.05 in the
    first window and 0.2 − 0.15 = +0.05 in the second (RMSE 0.05)."""
    t = np.arange(100) * 10_000_000  # 1 s at 100 Hz: samples 0-49, then 50-99 from t = 0.5 s
    r = np.sin(np.linspace(0, 3, 100))
    first = np.arange(100) < 50
    m = r + np.where(first, 0.1, 0.2)
    c = r - np.where(first, 0.3, 0.2)  # best weight: 0.1 / 0.4 = 0.25, then 0.2 / 0.4 = 0.5
    out = oracle_blend(t, m, c, r, 0.0, 1.0, 0.5)
    worst = float(np.abs(out - r).max())
    assert worst < 1e-12, f"the windowed oracle is off by up to {worst:.3f} (one global weight: 0.05)"
    w = oracle_weights(m, c, r, 0.0, 1.0)
    assert w == pytest.approx(0.375)
    global_err = w * c + (1 - w) * m - r
    assert np.allclose(global_err, np.where(first, -0.05, 0.05))
    assert np.sqrt(np.mean(global_err**2)) == pytest.approx(0.05)
    one_window = oracle_blend(t, m, c, r, 0.0, 1.0, 1.0)  # a window as long as the run: the global weight
    np.testing.assert_allclose(one_window - r, global_err, atol=1e-12)


def test_force_errors():
    measured = np.zeros((4, 3))
    measured[:, 2] = [0.0, 2.0, 4.0, 2.0]
    rendered = measured.copy()
    rendered[:, 2] += 1.0
    e = force_errors(rendered, measured)
    assert e["rmse_n"] == 1.0 and e["nrmse"] == 0.25


def test_offline_loop_figures_are_marked_simulated(tmp_path):
    """Simulated time has no lateness or overruns: an offline run reports null, not a measured 0."""
    from common.scenario import load_scenario
    from teleop.cli import write_metrics
    from teleop.offline import run_offline

    s = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "dual_pilot.toml")
    s = msgspec.structs.replace(s, duration_s=2.0)
    run_offline(s, tmp_path, rerun=False)
    for lp in write_metrics(tmp_path)["loop"].values():
        assert lp["simulated"] is True and lp["overrun_ratio"] is None and lp["missed_ticks"] is None
        assert lp["rate_hz"] == pytest.approx(1.0 / s.control_dt_s) and lp["step_us_p50"] > 0


def test_on_grid_puts_each_stamp_back_on_its_slot():
    t0, P = 1_000, 10
    late = np.array([1_000, 1_003, 1_019, 1_020, 1_029, 995])  # on, 3 and 9 late, on, 9 late, before t0
    np.testing.assert_array_equal(on_grid(late, t0, P), [1_000, 1_000, 1_010, 1_020, 1_020, 990])


def _offline_run(tmp_path: Path, name: str, duration_s: float, **changes) -> Path:
    from common.scenario import load_scenario, scenario_from_dict
    from teleop.offline import run_offline

    s = msgspec.structs.replace(load_scenario(SCENARIOS / f"{name}.toml"), duration_s=duration_s)
    if changes:
        s = scenario_from_dict(msgspec.to_builtins(s) | changes)
    run_offline(s, tmp_path, rerun=False)
    return tmp_path


RECEIVE_STAMPED = {"forward_delay_s", "backward_delay_s", "copilot_delay_s"}


def test_tick_stamps_late_by_different_amounts_per_station_give_the_offline_metrics(tmp_path):
    """A distributed run stamps each tick's records with the time that tick started (its `loop` record:
    slot + lateness), and the slave's state after the physics with that start plus a period; the lateness
    differs per station and tick, here up to 0.9 period and, in one stretch, 1.5 periods (a backlog after
    overruns). Matched to their ticks, the metrics are the offline ones; sampled as stamped, about half the
    slave's ticks would see the master's previous tick."""
    from common.metrics import compute_metrics
    from common.signals import read_signals

    run = _offline_run(tmp_path, "triple_pilot", 4.0)
    exact = compute_metrics(read_signals(run))
    stations = read_signals(run)
    rng = np.random.default_rng(0)
    t0 = int(stations["slave"].meta["t0_ns"])
    P = int(round(stations["slave"].meta["control_dt_s"] * 1e9))
    after_physics = {"ee", "force_measured", "joints"}  # the slave records these at the tick's end
    for st in stations.values():
        lateness = rng.integers(0, int(0.9 * P), size=1000)  # per tick of this station
        lateness[200:230] = int(1.5 * P)  # every start of this stretch a period and a half late
        for name, (t, v) in list(st.signals.items()):
            if name in RECEIVE_STAMPED:
                continue
            shift = P if name in after_physics else 0
            k = (t - shift - t0) // P
            if name == "loop":
                st.signals[name] = (t, np.column_stack([lateness[k], v[:, 1:]]))
            else:
                st.signals[name] = (t + lateness[k], v)
    late = compute_metrics(stations)
    for key in ("restored_vs_master_fused", "final_vs_ref", "slave_ee_vs_final", "delayed_vs_master_fused"):
        assert late["rmse_x"][key] == pytest.approx(exact["rmse_x"][key], rel=1e-12), key
    for group in ("final_vs_ref_x", "restored_vs_master_fused_x", "force_direct_reflection"):
        assert late["baselines"][group] == pytest.approx(exact["baselines"][group], rel=1e-12), group
    assert late["force"]["rmse_n"] == pytest.approx(exact["force"]["rmse_n"], rel=1e-12)


def test_a_late_co_pilot_gives_finite_baselines_over_the_same_ticks(tmp_path):
    """The co-pilot's enable switch is released for the first 3 s: before its first command the co-pilot
    baselines have no input; they are taken over the ticks where it has one, as copilot_vs_ref is, and
    metrics.json holds no NaN."""
    import json

    from common.scenario import load_scenario
    from teleop.cli import write_metrics

    base = msgspec.to_builtins(load_scenario(SCENARIOS / "triple_pilot.toml"))
    copilot = base["copilot"] | {"disengaged": [{"start_s": 0.0, "duration_s": 3.0}]}
    run = _offline_run(tmp_path, "triple_pilot", 6.0, copilot=copilot)
    m = write_metrics(run)

    def no_nan(text: str):
        raise AssertionError(f"metrics.json holds {text}")

    json.loads((run / "metrics.json").read_text(), parse_constant=no_nan)
    arb = m["baselines"]["final_vs_ref_x"]
    assert all(isinstance(arb[k], float) for k in arb), arb
    assert arb["copilot_only"] == pytest.approx(m["rmse_x"]["copilot_vs_ref"], rel=1e-12)


def test_a_master_that_never_hears_the_slave_has_no_force_figures(tmp_path):
    """A backward outage over the whole run: no slave state reaches the master, so the force figures are
    null, and the metrics are still written."""
    from teleop.cli import write_metrics

    outage = [{"at_s": 0.0, "kind": "outage", "duration_s": 10.0, "direction": "backward"}]
    from common.scenario import load_scenario

    link = msgspec.to_builtins(load_scenario(SCENARIOS / "triple_pilot.toml").link) | {"events": outage}
    m = write_metrics(_offline_run(tmp_path, "triple_pilot", 3.0, link=link))
    assert m["baselines"]["force_direct_reflection"] == {"rmse_n": None, "nrmse": None}
    assert m["rmse_x"]["final_vs_ref"] is not None


def test_a_udp_link_that_reorders_counts_out_of_order_not_replays(tmp_path):
    """Over a `udp` link whose jitter exceeds the send period, datagrams overtake each other; each
    receiver (the slave for master and co-pilot commands, the master for slave states) drops each
    overtaken message as `out_of_order`, and nothing is counted as a replay, because nothing was sent
    twice. (Deterministic: an offline run with a seeded link.)"""
    from teleop.cli import write_metrics

    link = {"forward_delay_s": 0.5, "backward_delay_s": 0.5, "mode": "udp", "jitter_s": 0.03, "seed": 3}
    m = write_metrics(_offline_run(tmp_path, "triple_pilot", 3.0, link=link))
    assert m["rejected"].get("out_of_order", 0) > 10, m["rejected"]
    assert "duplicate_or_replay" not in m["rejected"], m["rejected"]


def test_a_free_task_writes_null_for_every_target_figure_and_reports_engagement(tmp_path) -> None:
    """`[task] target = false` (live pilots exploring): no `*_vs_ref` and no target baseline is computed,
    what needs no target still is (restoration, tracking, delays), and the engagement is reported."""
    from common.metrics import compute_metrics
    from common.scenario import scenario_from_dict
    from common.signals import read_signals
    from teleop.offline import run_offline

    s = scenario_from_dict(
        {
            "duration_s": 4.0,
            "task": {"target": False},
            "masters": [{"disengaged": [{"start_s": 1.0, "duration_s": 1.0}]}, {}],
            "arbitration": {"mode": "unknown_target"},
        }
    )
    run_offline(s, tmp_path, rerun=False)
    m = compute_metrics(read_signals(tmp_path))
    assert m["has_target"] is False
    assert all(v is None for k, v in m["rmse_x"].items() if k.endswith("_vs_ref")), m["rmse_x"]
    assert set(m["baselines"]["final_vs_ref_x"].values()) == {None}
    assert None not in (m["rmse_x"]["restored_vs_master_fused"], m["rmse_x"]["slave_ee_vs_final"])
    assert m["engagement"] == {"master_1": 0.75, "master_2": 1.0}
