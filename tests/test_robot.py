"""Tests of the simulated slave robot: URDF against KUKA's table, IK tracking, limits, contact, isolation."""

from __future__ import annotations

import logging
import math
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from common.materials import MATERIALS, Material, get_material
from slave_station.robot import JOINT_SPEED_MARGIN, IiwaSim, RobotConfig, RobotState

logger = logging.getLogger(__name__)

DT_S = 0.01
POS_LIMIT_DEG = [170, 120, 170, 120, 170, 120, 175]
VEL_LIMIT_DEG_S = [85, 85, 100, 75, 130, 135, 135]
EFFORT_N_M = [320, 320, 176, 176, 110, 40, 40]
MASS_KG = [6.404, 7.890, 2.540, 4.820, 1.760, 2.500, 0.420]
AXES = [(0, 0, 1), (0, 1, 0), (0, 0, 1), (0, -1, 0), (0, 0, 1), (0, 1, 0), (0, 0, 1)]
JOINT_Z_M = [0.1575, 0.360, 0.5645, 0.780, 0.9645, 1.180, 1.261]  # A1..A7 in the zero pose
FLANGE_Z_M = 1.306


def circle(
    t_s: float, center=(0.55, 0.0, 0.25), radius_m: float = 0.10, period_s: float = 10.0
) -> np.ndarray:
    """The task circle of common.task (x = cx + r sin ωt, y = cy + r cos ωt)."""
    w = 2 * math.pi / period_s
    return np.array(
        [center[0] + radius_m * math.sin(w * t_s), center[1] + radius_m * math.cos(w * t_s), center[2]]
    )


def hold(sim: IiwaSim, target_m: np.ndarray, ticks: int) -> RobotState:
    for _ in range(ticks):
        sim.command(target_m)
        state = sim.step()
    return state


def descend_and_press(sim: IiwaSim, xy_m=(0.55, 0.0), depth_m: float = 0.002) -> list[RobotState]:
    """Lower the pen from 5 cm above the surface to `depth_m` into it, then hold; returns the held states."""
    top = sim.cfg.surface_top_z_m
    for k in range(120):
        z = max(top - depth_m, top + 0.05 - 0.0005 * k)
        sim.command(np.array([xy_m[0], xy_m[1], z]))
        sim.step()
    return [hold(sim, np.array([xy_m[0], xy_m[1], top - depth_m]), 1) for _ in range(50)]


@pytest.fixture
def sim_free():
    """A robot with no surface at all."""
    with IiwaSim(RobotConfig(surface="none")) as sim:
        yield sim


# --- URDF ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def urdf_root() -> ET.Element:
    text = IiwaSim.URDF_PATH.read_text()
    assert "package://" not in text and "xacro" not in text.replace("no xacro", "")
    return ET.fromstring(text)


def test_urdf_joint_table_matches_kuka(urdf_root: ET.Element) -> None:
    joints = {j.get("name"): j for j in urdf_root.iter("joint")}
    for i in range(7):
        j = joints[f"iiwa_joint_{i + 1}"]
        assert j.get("type") == "revolute"
        lim = j.find("limit")
        assert float(lim.get("lower")) == pytest.approx(-math.radians(POS_LIMIT_DEG[i]), abs=1e-6)
        assert float(lim.get("upper")) == pytest.approx(math.radians(POS_LIMIT_DEG[i]), abs=1e-6)
        assert float(lim.get("velocity")) == pytest.approx(math.radians(VEL_LIMIT_DEG_S[i]), abs=1e-6)
        assert float(lim.get("effort")) == pytest.approx(EFFORT_N_M[i])
        assert tuple(float(v) for v in j.find("axis").get("xyz").split()) == AXES[i]


def test_urdf_masses_and_lengths_match_kuka(urdf_root: ET.Element) -> None:
    links = {link.get("name"): link for link in urdf_root.iter("link")}
    for i, mass in enumerate(MASS_KG):
        link = links[f"iiwa_link_{i + 1}"]
        assert float(link.find("inertial/mass").get("value")) == pytest.approx(mass)
        inertia = link.find("inertial/inertia")
        assert all(float(inertia.get(k)) > 0 for k in ("ixx", "iyy", "izz"))
        assert link.find("visual/geometry/cylinder") is not None
        assert link.find("collision/geometry/cylinder") is not None
    # Chain the joint origins (all parallel frames in the zero pose) from the base up.
    joints = {j.find("child").get("link"): j for j in urdf_root.iter("joint")}
    z, heights, link = 0.0, {}, "tool_tip"
    chain = []
    while link in joints:
        chain.append(joints[link])
        link = joints[link].find("parent").get("link")
    assert link == "iiwa_link_0"
    for j in reversed(chain):
        origin = [float(v) for v in j.find("origin").get("xyz").split()]
        assert origin[:2] == [0.0, 0.0] and j.find("origin").get("rpy") in (None, "0 0 0")
        z += origin[2]
        heights[j.get("name")] = z
    for i, expected in enumerate(JOINT_Z_M):
        assert heights[f"iiwa_joint_{i + 1}"] == pytest.approx(expected, abs=1e-9)
    assert heights["tool_joint"] == pytest.approx(FLANGE_Z_M, abs=1e-9)  # the flange
    # The DH d's of §9: d1 = 0.360, d3 = 0.420, d5 = 0.400, d7 = 0.126.
    assert heights["iiwa_joint_4"] - heights["iiwa_joint_2"] == pytest.approx(0.420)
    assert heights["iiwa_joint_6"] - heights["iiwa_joint_4"] == pytest.approx(0.400)
    assert heights["tool_joint"] - heights["iiwa_joint_6"] == pytest.approx(0.126)
    # The pen: fixed, 0.10 m, 0.05 kg, with a tip frame at its end.
    assert joints["tool"].get("type") == "fixed" and joints["tool"].get("name") == "tool_joint"
    assert joints["tool_tip"].get("type") == "fixed"
    assert heights["tool_tip_joint"] - heights["tool_joint"] == pytest.approx(0.10)
    assert float(links["tool"].find("inertial/mass").get("value")) == pytest.approx(0.05)


def test_rerun_urdf_loader_reads_it() -> None:
    urdf = pytest.importorskip("rerun.urdf")
    path = IiwaSim.URDF_PATH
    tree = urdf.UrdfTree.from_file_path(path)
    joints = {j.name: j.joint_type for j in tree.joints()}
    assert joints == {
        **{f"iiwa_joint_{i}": "revolute" for i in range(1, 8)},
        "tool_joint": "fixed",
        "tool_tip_joint": "fixed",
    }


def test_pybullet_reads_the_same_limits(sim_free: IiwaSim) -> None:
    np.testing.assert_allclose(sim_free.upper_rad, np.radians(POS_LIMIT_DEG), atol=1e-6)
    np.testing.assert_allclose(sim_free.velocity_limit_rad_s, np.radians(VEL_LIMIT_DEG_S), atol=1e-6)
    np.testing.assert_allclose(sim_free.effort_limit_n_m, EFFORT_N_M)


# --- pose and tracking -----------------------------------------------------------------------------------


def test_reset_pose_points_tool_down_near_home(sim_free: IiwaSim) -> None:
    sim_free.command(np.array([0.45, 0.15, 0.35]))
    for _ in range(30):
        sim_free.step()
    state = sim_free.reset()
    np.testing.assert_allclose(state.joint_pos_rad, sim_free.cfg.rest_posture_rad, atol=1e-12)
    tool_z = sim_free.tool_rotation()[:, 2]
    assert tool_z @ np.array([0.0, 0.0, -1.0]) > math.cos(math.radians(0.5))
    np.testing.assert_allclose(state.ee_pos_m, [0.55, 0.0, 0.25], atol=2e-3)
    np.testing.assert_allclose(sim_free.home_tool_pos_m(), state.ee_pos_m, atol=1e-9)
    assert np.linalg.norm(state.ee_vel_m_s) < 1e-6
    # Elbow up: the elbow (A4) sits above the shoulder (A2).
    assert state.joint_pos_rad[3] < 0 < state.joint_pos_rad[1]


def test_tracks_circle_in_free_air_within_3_mm(sim_free: IiwaSim) -> None:
    sim_free.reset()
    # The circle starts 0.1 m from home: no joint limits allow that in a tick, so go there first.
    hold(sim_free, circle(0.0), 100)
    errors_m, tilts_deg, wall_s = [], [], []
    for k in range(300):  # 3 s at 100 Hz
        target = circle((k + 1) * DT_S)
        t0 = time.perf_counter()
        sim_free.command(target)
        state = sim_free.step()
        wall_s.append(time.perf_counter() - t0)
        errors_m.append(np.linalg.norm(state.ee_pos_m - target))
        tilts_deg.append(math.degrees(math.acos(min(1.0, -sim_free.tool_rotation()[2, 2]))))
    errors_m = np.array(errors_m)
    logger.info("command()+step(): mean %.3f ms per tick", 1e3 * float(np.mean(wall_s)))
    assert errors_m[30:].max() < 3e-3
    assert max(tilts_deg) < 1.0
    # A held target is reached within 1 mm after a few ticks.
    state = hold(sim_free, circle(3.0), 5)
    assert np.linalg.norm(state.ee_pos_m - circle(3.0)) < 1e-3


def test_joint_targets_respect_speed_and_position_limits(sim_free: IiwaSim) -> None:
    sim_free.reset()
    limit_step = sim_free.velocity_limit_rad_s * DT_S  # the datasheet limit over one tick
    step_max = JOINT_SPEED_MARGIN * limit_step  # what the targets may use: 1 % below the limit
    saturated = False
    # Far from rest, then out of reach (which reverses several joints at full speed). At a sudden reversal the
    # effort limits cannot always stop a joint within one physics step, so the measured motion may exceed the
    # (strictly clipped) targets' speed by a few per cent.
    for target, tolerance in (([0.3, 0.45, 0.55], 1.005), ([2.0, -2.0, 0.1], 1.10)):
        for _ in range(60):
            q_before = sim_free.state().joint_pos_rad
            q_cmd = sim_free.command(np.array(target))
            q_after = sim_free.step().joint_pos_rad
            assert np.all(np.abs(q_cmd - q_before) <= step_max + 1e-12)
            assert np.all(np.abs(q_after - q_before) <= limit_step * tolerance)  # measured, vs the datasheet
            assert np.all(q_cmd >= sim_free.lower_rad) and np.all(q_cmd <= sim_free.upper_rad)
            saturated |= bool(np.any(np.abs(q_cmd - q_before) > 0.999 * step_max))
    assert saturated  # the clip was actually exercised


def test_command_rejects_bad_targets(sim_free: IiwaSim) -> None:
    with pytest.raises(ValueError):
        sim_free.command(np.array([0.5, 0.0]))
    with pytest.raises(ValueError):
        sim_free.command(np.array([0.5, np.nan, 0.2]))


# --- forces ----------------------------------------------------------------------------------------------


def test_free_air_force_is_zero(sim_free: IiwaSim) -> None:
    state = sim_free.reset()
    assert np.linalg.norm(state.force_n) < 0.2
    hold(sim_free, circle(0.0), 100)
    for k in range(100):
        sim_free.command(circle((k + 1) * DT_S))
        assert np.linalg.norm(sim_free.step().force_n) < 0.2


def test_above_the_surface_no_force() -> None:
    with IiwaSim(RobotConfig(surface="hard_silicon")) as sim:
        state = hold(sim, np.array([0.55, 0.0, sim.cfg.surface_top_z_m + 0.005]), 50)
        assert np.linalg.norm(state.force_n) < 0.2


def test_pressing_into_soft_silicon_pushes_up_with_plausible_force() -> None:
    with IiwaSim(RobotConfig(surface="soft_silicon")) as sim:
        states = descend_and_press(sim, depth_m=0.002)
    forces = np.array([s.force_n for s in states])
    fz = forces[:, 2]
    # Hertz law (common.materials): 4.2 N at 2 mm. Laterally only static friction holding what the stop
    # from 5 cm/s left: the tip ~5 µm off target in x, 2.2 N (0.51 F_z; 1.0 N, 0.21 F_z, on the linear
    # Kelvin–Voigt contact before 2026-12-15). The solver keeps it within μ F_z = F_z by construction, so
    # the bound here is tighter than that: a lateral load near sliding would be a new artefact.
    assert np.all(fz > 0)
    assert 3.0 < fz.mean() < 8.0
    assert (np.linalg.norm(forces[:, :2], axis=1) < 0.6 * fz).all()
    assert states[-1].ee_pos_m[2] == pytest.approx(0.198, abs=5e-4)


def test_harder_material_gives_more_force() -> None:
    fz_n = {}
    for name in ("sponge", "soft_silicon", "hard_silicon"):
        with IiwaSim(RobotConfig(surface=name)) as sim:
            fz_n[name] = float(np.mean([s.force_n[2] for s in descend_and_press(sim, depth_m=0.002)]))
    assert 0 < fz_n["sponge"] < fz_n["soft_silicon"] < fz_n["hard_silicon"]
    for name, fz in fz_n.items():  # within 25 % of k·δ (stiffness_n_m is the secant at 2 mm)
        assert fz == pytest.approx(MATERIALS[name].stiffness_n_m * 0.002, rel=0.25)


@pytest.mark.parametrize("name", ["hard_silicon", "soft_silicon", "sponge"])
def test_held_force_follows_the_hertz_law_not_a_linear_spring(name: str) -> None:
    """The held force at the flange sensor is k_hc δ^1.5 (common.materials): at 1 mm it is 0.5^1.5 ≈ 0.35
    of the force at 2 mm, where a linear spring would give 0.5."""
    m = get_material(name)
    fz_n = {}
    for depth_m in (0.001, 0.002, 0.003):
        with IiwaSim(RobotConfig(surface=name)) as sim:
            states = descend_and_press(sim, depth_m=depth_m)
            indent_m = sim.cfg.surface_top_z_m - states[-1].ee_pos_m[2]
        fz_n[depth_m] = states[-1].force_n[2]
        assert fz_n[depth_m] == pytest.approx(m.normal_force_n(indent_m, 0.0), rel=0.03)
    assert fz_n[0.001] / fz_n[0.002] == pytest.approx(0.5**1.5, abs=0.02)
    assert fz_n[0.003] / fz_n[0.002] == pytest.approx(1.5**1.5, abs=0.05)


def press_and_lift(
    name: str, period_s: float, control_dt_s: float = 0.01
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One cosine cycle from 2 mm above the surface to 3 mm into it and back: depth (m), its rate (m/s,
    > 0 pressing in) and the measured normal force (N) per tick. At a 1 kHz tick one physics step a tick."""
    substeps = 4 if control_dt_s == 0.01 else 1
    with IiwaSim(RobotConfig(surface=name, control_dt_s=control_dt_s, substeps=substeps)) as sim:
        top = sim.cfg.surface_top_z_m
        xy = (0.55, 0.0)
        hold(sim, np.array([*xy, top + 0.002]), int(0.6 / control_dt_s))
        n = int(round(period_s / sim.cfg.control_dt_s))
        depth, rate, force = [], [], []
        for k in range(n):
            sim.command(np.array([*xy, top + 0.002 - 0.0025 * (1.0 - math.cos(2.0 * math.pi * k / n))]))
            st = sim.step()
            depth.append(top - st.ee_pos_m[2])
            rate.append(-st.ee_vel_m_s[2])
            force.append(st.force_n[2])
    return np.array(depth), np.array(rate), np.array(force)


@pytest.mark.parametrize(
    ("name", "period_s", "control_dt_s"),
    [
        ("hard_silicon", 0.5, 0.01),
        ("soft_silicon", 2.0, 0.01),
        ("soft_silicon", 0.5, 0.01),
        ("sponge", 2.0, 0.01),
        ("sponge", 0.5, 0.01),
        ("sponge", 0.5, 0.001),
    ],
)
def test_pressing_and_lifting_follow_the_hunt_crossley_law(name: str, period_s: float, control_dt_s) -> None:
    """Over a whole press and lift the measured force is the law's F = k_hc δ^1.5 + λ δ^1.5 δ̇ at the
    measured depth and rate (1 % of the force at 2 mm; a Kelvin–Voigt sponge is off by 30 %, a
    Hunt–Crossley stiffness with constant damping by 17 %, the depth without look-ahead by 6 % in the
    0.5 s cycle). Near first touch the force is small (no Kelvin–Voigt jump to c·δ̇), it never pulls, and
    it lies above the elastic force pressing in and below it coming out (the loop)."""
    m = get_material(name)
    f_ref = m.normal_force_n(0.002, 0.0)
    depth, rate, force = press_and_lift(name, period_s, control_dt_s)
    law = np.array([m.normal_force_n(d, r) for d, r in zip(depth, rate, strict=True)])
    assert np.sqrt(np.mean((force - law) ** 2)) < 0.01 * f_ref
    touching = (depth > 0.0) & (depth < 0.0002) & (rate > 1e-3)
    assert (force[touching] < 0.1 * f_ref).all()
    assert force.min() > -1e-3 * f_ref and np.abs(force[depth < 0.0]).max() < 1e-3 * f_ref
    elastic = np.array([m.normal_force_n(d, 0.0) for d in depth])
    near = np.abs(depth - 0.0015) < 0.0005
    loading, unloading = near & (rate > 1e-3), near & (rate < -1e-3)
    assert loading.any() and unloading.any()
    assert (force[loading] > elastic[loading]).all() and (force[unloading] < elastic[unloading]).all()


def test_contact_coefficients_give_each_law() -> None:
    from common.materials import MIN_CONTACT_DEPTH_M, REFERENCE_DEPTH_M

    kv = Material("kv", stiffness_n_m=2.5e3, damping_n_s_m=50.0, lateral_friction=1.0)
    for depth_m in (0.0, 0.001, 0.003):  # Kelvin–Voigt: constant coefficients
        assert kv.contact_coefficients(depth_m) == (2.5e3, 50.0)
    assert kv.normal_force_n(0.002, 0.01) == pytest.approx(2.5e3 * 0.002 + 50.0 * 0.01)
    sponge = get_material("sponge")
    assert sponge.contact_coefficients(REFERENCE_DEPTH_M) == pytest.approx(
        (sponge.stiffness_n_m, sponge.damping_n_s_m)
    )
    for depth_m, rate_m_s in ((0.0005, 0.01), (0.002, -0.005), (0.0035, 0.02)):
        k, d = sponge.contact_coefficients(depth_m)  # the secant reproduces the law at that depth
        assert k * depth_m + d * rate_m_s == pytest.approx(sponge.normal_force_n(depth_m, rate_m_s))
    k_hc = sponge.stiffness_n_m * REFERENCE_DEPTH_M**-0.5
    lam = sponge.damping_n_s_m * REFERENCE_DEPTH_M**-1.5
    assert sponge.normal_force_n(0.001, 0.01) == pytest.approx(k_hc * 0.001**1.5 + lam * 0.001**1.5 * 0.01)
    assert sponge.contact_coefficients(0.0) == sponge.contact_coefficients(MIN_CONTACT_DEPTH_M)
    assert all(v > 0.0 for v in sponge.contact_coefficients(0.0))  # PyBullet needs K·dt + D > 0
    assert sponge.normal_force_n(0.0, 0.1) == 0.0 and sponge.normal_force_n(0.001, -1.0) == 0.0
    with pytest.raises(ValueError, match="hunt_crossley_exponent"):
        Material(
            "bad", stiffness_n_m=1.0, damping_n_s_m=1.0, lateral_friction=0.5, hunt_crossley_exponent=0.5
        )


def test_hertz_materials_from_their_moduli(urdf_root: ET.Element) -> None:
    """k_hc = (4/3) E/(1 − ν²) √R for the URDF's tip ball, and the documented forces at 2 mm."""
    from common.materials import PEN_TIP_RADIUS_M, hertz_material

    radii = [float(s.get("radius")) for s in urdf_root.iter("sphere")]
    assert radii == [PEN_TIP_RADIUS_M]
    m = hertz_material("x", 1.5e6, 0.5, relaxation_time_s=0.005, lateral_friction=0.8)
    k_hc = 4.0 / 3.0 * 1.5e6 / 0.75 * math.sqrt(PEN_TIP_RADIUS_M)
    assert m.normal_force_n(0.001, 0.0) == pytest.approx(k_hc * 0.001**1.5)
    assert m.damping_n_s_m == pytest.approx(0.005 * m.stiffness_n_m)
    forces = {
        n: get_material(n).normal_force_n(0.002, 0.0) for n in ("hard_silicon", "soft_silicon", "sponge")
    }
    assert forces == pytest.approx({"hard_silicon": 16.9, "soft_silicon": 4.22, "sponge": 0.927}, rel=0.01)


# --- isolation and determinism ---------------------------------------------------------------------------


def test_two_sims_in_one_process_do_not_interfere() -> None:
    cfg = RobotConfig(surface="soft_silicon")
    targets = [circle(0.05 * k, center=(0.55, 0.0, 0.22)) for k in range(40)]
    with IiwaSim(cfg) as a, IiwaSim(cfg) as b:
        assert a._client != b._client
        hold(a, np.array([0.45, -0.1, 0.3]), 10)
        frozen = a.state()
        for x in targets:
            b.command(x)
            b.step()
        after = a.state()
        for field in ("ee_pos_m", "joint_pos_rad", "joint_vel_rad_s", "force_n"):
            np.testing.assert_array_equal(getattr(frozen, field), getattr(after, field))
        b_final = b.state()
    with IiwaSim(cfg) as c:  # a fresh sim fed the same commands lands on exactly the same state
        for x in targets:
            c.command(x)
            c.step()
        np.testing.assert_array_equal(c.state().joint_pos_rad, b_final.joint_pos_rad)
        np.testing.assert_array_equal(c.state().force_n, b_final.force_n)


def test_close_is_idempotent() -> None:
    sim = IiwaSim(RobotConfig(surface="none"))
    sim.close()
    sim.close()


# --- config and materials --------------------------------------------------------------------------------


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="valid"):
        RobotConfig(surface="wood")
    with pytest.raises(ValueError):
        RobotConfig(substeps=0)
    with pytest.raises(ValueError):
        RobotConfig(rest_posture_rad=(0.0,) * 6)


def test_materials_are_ordered_and_named() -> None:
    hard, soft, sponge = (get_material(n) for n in ("hard_silicon", "soft_silicon", "sponge"))
    assert hard.stiffness_n_m > soft.stiffness_n_m > sponge.stiffness_n_m > 0
    assert sponge.damping_n_s_m == max(m.damping_n_s_m for m in MATERIALS.values())
    for m in (hard, soft, sponge):
        assert 0.5 < m.stiffness_n_m * 0.002 < 25.0  # a few newtons at 2 mm
        assert m.has_surface
    assert not get_material("none").has_surface
    assert all(name == m.name for name, m in MATERIALS.items())
    with pytest.raises(ValueError, match="hard_silicon"):
        get_material("granite")
    with pytest.raises(ValueError):
        Material("bad", stiffness_n_m=-1.0, damping_n_s_m=1.0, lateral_friction=0.5)
    with pytest.raises(AttributeError):
        hard.stiffness_n_m = 1.0  # frozen
