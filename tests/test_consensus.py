"""Target-free arbitration (`consensus`): never reads the target, at most 2 s of history, meets its goals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.consensus import MAX_HISTORY_S, ConsensusArbitration, ConsensusSettings
from common.control import ArbitrationInput
from common.provenance import REPO_ROOT
from common.scenario import ScenarioError, load_scenario, scenario_from_dict
from common.signals import read_signals
from teleop.cli import write_metrics
from teleop.offline import run_offline
from teleop.report import variant

SCENARIOS = REPO_ROOT / "scenarios"
DT = 0.01
DELAY_S = 0.5

# fixed_half, master_only, copilot_only and the oracles on triple_pilot.toml as shipped, computed before
# issue 22 (31bdc33): the baselines do not depend on the arbitration that ran
PINNED = {
    "fixed_half": 0.011447013982708865,
    "master_only": 0.016706901737060003,
    "copilot_only": 0.01590925325479634,
    "oracle": 0.0011813136569182043,
    "oracle_per_step": 0.0010940551912352763,
}


def _circle(t: float) -> np.ndarray:
    w = 2 * math.pi / 10.0
    return np.array([0.55 + 0.1 * math.cos(w * t), 0.1 * math.sin(w * t), 0.2])


def _bump(t: float, start: float, dur: float, amp: float) -> float:
    if not start <= t <= start + dur:
        return 0.0
    return amp * 0.5 * (1 - math.cos(2 * math.pi * (t - start) / dur))


def _inputs(errors: dict[str, list[tuple[float, float, float]]], t_end: float = 12.0, ref=_circle):
    """ArbitrationInputs of two master operators (their commands DELAY_S old, restored exactly) and a
    co-pilot on a path, each with raised-cosine errors (start, duration, amplitude) on x."""

    def pos(name: str, t: float) -> np.ndarray:
        p = ref(t).copy()
        p[0] += sum(_bump(t, *e) for e in errors.get(name, []))
        return p

    out = []
    for i in range(int(t_end / DT)):
        t = i * DT
        ts = max(t - DELAY_S, 0.0)
        z = [pos("m1", ts), pos("m2", ts)]
        x_mc = 0.5 * (z[0] + z[1])
        X_d = np.zeros((3, 3))
        X_d[:, 0] = x_mc
        X_mf = np.zeros((3, 3))
        X_mf[:, 0] = 0.5 * (pos("m1", t) + pos("m2", t))  # an exact restoration of the fusion
        X_cpf = np.zeros((3, 3))
        X_cpf[:, 0] = pos("c", t)
        ops = [(1, z[0].tolist()), (2, z[1].tolist())]
        out.append(ArbitrationInput(X_mf, X_cpf, ref(t), DT, X_d, ops, ts, t))
    return out


def _run(inputs, **kw) -> tuple[np.ndarray, np.ndarray]:
    a = ConsensusArbitration((0.0, 1.0), 0.5, 5.0, ConsensusSettings(**kw))
    W, S = [], []
    for inp in inputs:
        W.append(a.weights(inp)[0])
        S.append(a.source_weights[:, 0].copy())
    return np.array(W), np.array(S)


def test_weights_never_read_the_target():
    inputs = _inputs({"m1": [(3.0, 2.0, 0.05)], "c": [(7.0, 3.0, -0.05)]})
    W, S = _run(inputs)
    for inp in inputs:  # another target, and none at all
        inp.x_ref_m = np.array([9.0, -9.0, 9.0])
    assert np.array_equal(_run(inputs)[0], W)
    for inp in inputs:
        inp.x_ref_m = None
    W2, S2 = _run(inputs)
    assert np.array_equal(W2, W) and np.array_equal(S2, S)


def test_nothing_older_than_two_seconds_is_read():
    """Two runs that differ only up to 6 s: from 6 s + MAX_HISTORY_S on their target weights agree."""
    a = _inputs({"m1": [(1.0, 2.0, 0.05)], "m2": [(2.0, 3.0, -0.04)], "c": [(3.0, 2.5, 0.06)]})
    b = _inputs({"c": [(0.5, 3.0, -0.05)], "m2": [(4.0, 2.0, 0.05)]})
    k = int(round(6.0 / DT))
    mixed = b[:k] + a[k:]
    _, S_a = _run(a)
    _, S_m = _run(mixed)
    after = int(round((6.0 + MAX_HISTORY_S) / DT))
    assert ConsensusSettings().history_s <= MAX_HISTORY_S
    np.testing.assert_array_equal(S_m[after:], S_a[after:])
    assert not np.array_equal(S_m[k:after], S_a[k:after])  # and the earlier part did matter


def test_a_master_erring_alone_is_outvoted():
    inputs = _inputs({"m2": [(3.0, 2.0, 0.05)]})
    W, S = _run(inputs)
    i = int(round((3.0 + DELAY_S + 1.0) / DT))  # the middle of the error, as the slave sees it
    assert S[i, 1] < 0.05  # master 2's weight
    assert W[i] > 0.9  # the co-pilot takes over: the fused master's restoration carries the error


def test_two_masters_making_the_same_mistake_do_not_outvote_a_smooth_copilot():
    inputs = _inputs({"m1": [(3.0, 2.5, 0.06)], "m2": [(3.3, 2.0, 0.05)]})
    W, _ = _run(inputs)
    window = slice(int(round((3.0 + DELAY_S + 0.6) / DT)), int(round((5.0 + DELAY_S) / DT)))
    assert W[window].min() > 0.9


def test_a_copilot_erring_alone_is_outvoted():
    inputs = _inputs({"c": [(3.0, 3.0, 0.05)]})
    W, _ = _run(inputs)
    i = int(round(4.5 / DT))
    assert W[i] < 0.1


def test_all_agreeing_is_the_fixed_half():
    W, S = _run(_inputs({}))
    assert np.allclose(W[300:], 0.5, atol=0.05)
    assert np.allclose(S[300:], 1 / 3, atol=0.05)


def test_the_default_mode_follows_the_target(tmp_path):
    s = load_scenario(SCENARIOS / "triple_pilot.toml")
    d = s.to_dict()
    d["arbitration"].pop("mode")
    assert scenario_from_dict(d).arbitration.mode == "ddpg"
    d["task"]["target"] = False
    assert scenario_from_dict(d).arbitration.mode == "consensus"
    d["arbitration"]["mode"] = "ddpg"
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(d)
    assert "\n" not in str(e.value) and '"ddpg" reads the task target' in str(e.value)


def test_a_live_pilot_without_a_target_cannot_select_ddpg():
    s = load_scenario(SCENARIOS / "live_console.toml")
    d = s.to_dict()
    d["task"]["target"] = False
    d["arbitration"].pop("mode")
    assert scenario_from_dict(d).arbitration_mode == "consensus"
    d["arbitration"]["mode"] = "ddpg"
    with pytest.raises(ScenarioError, match="reads the task target"):
        scenario_from_dict(d)


@pytest.fixture(scope="module")
def triple_consensus(tmp_path_factory):
    out = tmp_path_factory.mktemp("triple_consensus")
    s = variant(load_scenario(SCENARIOS / "triple_pilot.toml"), **{"arbitration.mode": "consensus"})
    run_offline(s, out, rerun=False)
    return out, write_metrics(out)


def test_baselines_are_computed_as_before(triple_consensus):
    _, m = triple_consensus
    b = m["baselines"]["final_vs_ref_x"]
    for k, v in PINNED.items():
        assert b[k] == pytest.approx(v, rel=1e-9), k


def test_consensus_meets_its_goals_on_triple_pilot(triple_consensus):
    out, m = triple_consensus
    assert m["provenance"]["arbitration"] == "consensus"
    b = m["baselines"]["final_vs_ref_x"]
    final = m["rmse_x"]["final_vs_ref"]
    assert final <= 0.5 * b["fixed_half"] and final <= 2.0 * b["oracle"], (final, b)
    slave = read_signals(out)["slave"]
    _, w = slave.get("source_weights")
    assert w.shape[1] == 3 and np.allclose(w.sum(axis=1), 1.0)


def test_human_gestures_err_only_in_their_slots(tmp_path):
    from common.operators import read_csv
    from teleop.arbitration_eval import SCHEDULES, SLOT_S, human_set

    label, s = human_set("tune", tmp_path)[0]
    assert label == "paper_0" and len(s.masters) == 2 and s.copilot.enabled and s.task.has_target
    from common.assembly import task_path

    for op, pilot in ((s.masters[0], "m1"), (s.masters[1], "m2"), (s.copilot, "c")):
        t, xyz = read_csv(op.replay_csv)
        off = xyz[:, 0] - task_path(s).position_m(t)[:, 0]
        slot = np.floor(t / SLOT_S).astype(int)
        erring = np.isin(slot, SCHEDULES["paper"][pilot])
        assert np.abs(off[~erring]).max() < 1e-12 and np.abs(off[erring]).max() > 0.02


def test_the_section_states_what_its_figures_say(tmp_path):
    from teleop.arbitration_eval import section, verdict

    def f(final, half, oracle, n=3):
        return {"final": final, "fixed_half": half, "oracle": oracle, "sources": n}

    rows = {
        "shipped/consensus": {
            "triple_pilot/seed0": f(0.002, 0.011, 0.0012),
            "dual_pilot/seed0": f(0.016, 0.017, 0.004, 2),
        },
        "shipped/ddpg": {
            "triple_pilot/seed0": f(0.001, 0.011, 0.0012),
            "dual_pilot/seed0": f(0.004, 0.017, 0.004, 2),
        },
        "heldout/consensus": {
            "slow/seed100": f(0.003, 0.010, 0.001),
            "slow/seed101": f(0.002, 0.010, 0.0012),
        },
    }
    assert verdict(rows["heldout/consensus"]["slow/seed100"]) is False
    assert verdict(rows["shipped/consensus"]["dual_pilot/seed0"]) is None
    md = section(rows)
    assert "observes the closed-form per-step weight" in md
    assert "meets both goals on 1 of 1 scenarios" in md
    assert "meets both goals on 1 of 2 scenarios with three or more sources (misses: slow/seed100)" in md
    assert "0.94× fixed_half" in md  # 16/17


def test_a_run_with_another_task_path_gets_identical_weights(tmp_path):
    """The same replayed pilots under two task paths (and none): the slave's weights are equal bit for bit."""
    from teleop.arbitration_eval import human_set

    _, s = human_set("tune", tmp_path / "csv")[0]
    s = variant(s, **{"arbitration.mode": "consensus", "duration_s": 8.0})
    runs = {}
    for name, task in (("circle", {}), ("figure8", {"task.shape": "figure8", "task.radius_m": 0.05})):
        run_offline(variant(s, **task), tmp_path / name, rerun=False)
        runs[name] = read_signals(tmp_path / name)["slave"]
    for signal in ("weight", "source_weights", "master_offset_m", "final"):
        a, b = runs["circle"].get(signal), runs["figure8"].get(signal)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]), signal
    _, w = runs["circle"].get("source_weights")
    assert w.min() < 0.1  # the gestures did move the weights
