"""Issue 5 test 5 (limits): a commanded 1 m jump → the target is clamped to the workspace and the speed
limit, and the iiwa's joints never exceed their rated velocities.

Short offline runs (`teleop.offline.run_offline`: the same station step code as the distributed run) of
triple_pilot: a normal one, and one without the co-pilot where both masters err by +0.5 m along x for 1.5 s,
so the fused master command X_mc steps about 0.5 m out of the workspace and back (1 m of commanded travel).
With a 0.1 s error the masters' Kalman filter smooths the step to about 0.2 m (measured), hence the longer
error. Figures are printed (`pytest -s`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.scenario import load_scenario
from common.signals import read_signals
from teleop.offline import run_offline

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "triple_pilot.toml"
DURATION_S = 5.0
DT_S = 0.01
JUMP_START_S = 2.0  # the masters' error; at the slave one 0.5 s link delay later
JUMP_DURATION_S = 1.5  # long enough for the masters' Kalman filter to follow the 0.5 m step (0.1 s: 0.2 m)
# KUKA LBR iiwa 14 R820 data sheet, max. joint speed A1..A7 (°/s).
IIWA14_MAX_JOINT_SPEED_DEG_S = np.array([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])
# The robot clips each tick's joint target, and caps its motors, at 99 % of the limits
# (slave_station/robot.py JOINT_SPEED_MARGIN), because PyBullet's position motor steps a hair past its
# target (measured at 100 %: A4 at 75.04 °/s = 1.0005 × its limit in the jump run; at 99 %: 0.991 ×).
# The measured joint speed must stay within the data sheet: no tolerance above it.
SIM_OVERSHOOT_TOLERANCE = 1.0


SHIPPED_RESTORATION = (
    '[restoration]\nmode = "scored_blend"  # predictors graded against the states that arrive later '
    "(common/scored_blend.py)"
)


def scenario_text(jump: bool, restoration: str = "none") -> str:
    text = SCENARIO.read_text().replace("duration_s = 20.0", f"duration_s = {DURATION_S}")
    assert SHIPPED_RESTORATION in text, "the scenario's restoration changed: update this test"
    if not jump:
        return text
    error = f'{{ start_s = {JUMP_START_S}, duration_s = {JUMP_DURATION_S}, amplitude_m = 0.5, axis = "x" }}'
    lines, out = text.splitlines(), []
    in_masters = False
    for line in lines:
        if line.startswith("[[masters]]"):
            in_masters = True
        elif line.startswith("["):
            in_masters = False
        if in_masters and line.startswith("errors = ["):
            line = f"errors = [\n  {error},"
        out.append(line)
    # Without the co-pilot the slave follows the masters alone (the learned arbitration would otherwise
    # hand the attentive co-pilot all authority and the target would never near the workspace's edge).
    # Restoration `none` hands the slave the step as sent; the shipped `scored_blend` is run too (its
    # predictors may anticipate the excursion's return, so there the target need not reach the edge).
    text = "\n".join(out).replace("[copilot]\nenabled = true", "[copilot]\nenabled = false") + "\n"
    return text.replace(SHIPPED_RESTORATION, f'[restoration]\nmode = "{restoration}"')


@pytest.mark.parametrize(
    ("jump", "restoration"),
    [(False, "scored_blend"), (True, "none"), (True, "scored_blend")],
    ids=["normal", "1m-jump", "1m-jump-blend"],
)
def test_joint_velocity_within_iiwa_limits_and_jump_clamped(tmp_path, jump, restoration):
    path = tmp_path / "scenario.toml"
    path.write_text(scenario_text(jump, restoration))
    s = load_scenario(path)
    assert s.duration_s == DURATION_S and s.restoration.mode == restoration
    if jump:
        assert all(any(e.amplitude_m == 0.5 for e in m.errors) for m in s.masters), "the jump is not in"
        assert not s.copilot.enabled
    run_offline(s, tmp_path / "run", rerun=False)
    slave = read_signals(tmp_path / "run")["slave"]
    _, q_rad = slave.get("joints")
    assert q_rad.shape[1] == 7
    speed_deg_s = np.degrees(np.abs(np.diff(q_rad, axis=0))) / DT_S  # Δq per 10 ms tick
    peak_deg_s = speed_deg_s.max(axis=0)
    ratio = peak_deg_s / IIWA14_MAX_JOINT_SPEED_DEG_S
    assert (ratio <= SIM_OVERSHOOT_TOLERANCE).all(), (peak_deg_s, IIWA14_MAX_JOINT_SPEED_DEG_S)

    t_x, x_target = slave.get("ee_target")
    step_m = np.linalg.norm(np.diff(x_target, axis=0), axis=1)
    lo, hi = np.array(s.safety.workspace_min_m), np.array(s.safety.workspace_max_m)
    assert ((x_target >= lo - 1e-9) & (x_target <= hi + 1e-9)).all(), "target outside the workspace box"
    assert step_m.max() <= s.safety.max_ee_speed_m_s * DT_S + 1e-9, step_m.max() / DT_S
    _, x_mc = slave.get("delayed")  # the master command X_mc as the slave received it
    jump_m = float(np.ptp(x_mc[:, 0]))
    if jump:
        assert jump_m >= 0.4, jump_m  # the fused master command did step by about the 0.5 m error
        assert x_mc[:, 0].max() > hi[0] + 0.1, "the commanded jump stayed inside the workspace"
        if restoration == "none":
            assert x_target[:, 0].max() >= hi[0] - 1e-6, "the target never reached the workspace edge"
    name = (f"1 m jump, restoration {restoration}") if jump else "normal"
    print(
        f"\n[limits] {name}: peak joint speed (°/s) {np.round(peak_deg_s, 1).tolist()} "
        f"= {np.round(ratio, 3).tolist()} of the iiwa 14 limits; "
        f"peak target speed {step_m.max() / DT_S:.3f} m/s (limit {s.safety.max_ee_speed_m_s}); "
        f"master command x range {jump_m:.3f} m, max {x_mc[:, 0].max():.3f} m; "
        f"target x max {x_target[:, 0].max():.3f} m (workspace max {hi[0]} m)"
    )
