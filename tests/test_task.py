"""Tests of the task reference path X_ref (common/task.py)."""

from __future__ import annotations

import numpy as np
import pytest

from common.task import TaskPath

SHAPES = ("circle", "figure8", "line")


def test_defaults_match_the_scenario_contract() -> None:
    p = TaskPath()
    assert p.shape == "circle" and p.radius_m == 0.10 and p.period_s == 10.0
    assert p.center_m == (0.55, 0.0, 0.198)


def test_circle_formula_and_radius() -> None:
    p = TaskPath(shape="circle", center_m=(0.5, 0.1, 0.2), radius_m=0.05, period_s=4.0)
    np.testing.assert_allclose(p.position_m(0.0), [0.5, 0.15, 0.2], atol=1e-15)
    np.testing.assert_allclose(p.position_m(1.0), [0.55, 0.1, 0.2], atol=1e-15)  # quarter lap
    t = np.linspace(0.0, 8.0, 801)
    xyz = p.position_m(t)
    assert xyz.shape == (801, 3)
    np.testing.assert_allclose(np.hypot(xyz[:, 0] - 0.5, xyz[:, 1] - 0.1), 0.05, atol=1e-12)
    np.testing.assert_allclose(xyz[:, 2], 0.2)


def test_figure8_and_line_formulas() -> None:
    t = np.linspace(0.0, 10.0, 101)
    w = 2 * np.pi / 10.0
    f8 = TaskPath(shape="figure8", center_m=(0.5, 0.0, 0.2), radius_m=0.1).position_m(t)
    np.testing.assert_allclose(f8[:, 0], 0.5 + 0.1 * np.sin(w * t), atol=1e-15)
    np.testing.assert_allclose(f8[:, 1], 0.1 * np.sin(w * t) * np.cos(w * t), atol=1e-15)
    line = TaskPath(shape="line", center_m=(0.5, -0.1, 0.2), radius_m=0.1).position_m(t)
    np.testing.assert_allclose(line[:, 1], -0.1)
    np.testing.assert_allclose(line[:, 0], 0.5 + 0.1 * np.sin(w * t), atol=1e-15)


def test_lift_formula_by_hand() -> None:
    """z = cz + lift_m·(1 − cos 2πt/T)/2: lowest at t = 0, cz + lift_m at T/2; the same by either path."""
    p = TaskPath(center_m=(0.5, 0.1, 0.2), lift_m=0.004, lift_period_s=2.0)
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 1.0 / 3.0])
    z = [0.2, 0.202, 0.204, 0.202, 0.2, 0.201]  # 1/3 s: cos(π/3) = 1/2, so lift_m/4
    np.testing.assert_allclose(p.position_m(t)[:, 2], z, rtol=0, atol=1e-15)
    scalar_z = [p.position_m(float(ti))[2] for ti in t]
    np.testing.assert_allclose(scalar_z, z, rtol=0, atol=1e-15, err_msg="scalar path")
    dense = p.position_m(np.linspace(0.0, 4.0, 4001))[:, 2]
    assert dense.min() == pytest.approx(0.2, abs=1e-15) and dense.max() == pytest.approx(0.204, abs=1e-15)
    # derivatives: ż = lift_m·(π/T)·sin(2πt/T), z̈ = lift_m·2(π/T)²·cos(2πt/T)
    assert p.velocity_m_s(0.5)[2] == pytest.approx(0.002 * np.pi, rel=1e-12)
    assert p.acceleration_m_s2(0.0)[2] == pytest.approx(0.002 * np.pi**2, rel=1e-12)
    assert p.acceleration_m_s2(1.0)[2] == pytest.approx(-0.002 * np.pi**2, rel=1e-12)


@pytest.mark.parametrize("shape", SHAPES)
def test_path_is_periodic(shape: str) -> None:
    p = TaskPath(shape=shape, period_s=3.0)
    t = np.linspace(0.0, 3.0, 37)
    np.testing.assert_allclose(p.position_m(t), p.position_m(t + 3.0), atol=1e-12)


@pytest.mark.parametrize("lift_m", [0.0, 0.004])
@pytest.mark.parametrize("shape", SHAPES)
def test_velocity_and_acceleration_are_the_derivatives(shape: str, lift_m: float) -> None:
    p = TaskPath(shape=shape, radius_m=0.12, period_s=5.0, lift_m=lift_m, lift_period_s=3.0)
    t = np.linspace(0.0, 10.0, 2001)
    h = 1e-5
    fd_v = (p.position_m(t + h) - p.position_m(t - h)) / (2 * h)
    np.testing.assert_allclose(p.velocity_m_s(t), fd_v, atol=1e-8)
    fd_a = (p.velocity_m_s(t + h) - p.velocity_m_s(t - h)) / (2 * h)
    np.testing.assert_allclose(p.acceleration_m_s2(t), fd_a, atol=1e-7)
    if lift_m == 0.0:
        assert np.all(p.velocity_m_s(t)[:, 2] == 0.0)


@pytest.mark.parametrize("lift_m", [0.0, 0.005])
@pytest.mark.parametrize("shape", SHAPES)
def test_scalar_and_vector_forms_agree(shape: str, lift_m: float) -> None:
    p = TaskPath(shape=shape, lift_m=lift_m, lift_period_s=3.0)
    t = np.array([0.0, 0.37, 2.5, 7.9])
    for fn in (p.position_m, p.velocity_m_s, p.acceleration_m_s2):
        vec = fn(t)
        assert vec.shape == (4, 3)
        assert fn(0.37).shape == (3,)
        np.testing.assert_array_equal(np.stack([fn(float(ti)) for ti in t]), vec)


def test_center_accepts_a_list_and_stores_a_tuple() -> None:
    p = TaskPath(center_m=[0.5, 0.0, 0.2])
    assert p.center_m == (0.5, 0.0, 0.2)
    hash(p)  # still usable as a frozen value


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"shape": "square"}, "shape"),
        ({"radius_m": 0.0}, "radius_m"),
        ({"radius_m": -0.1}, "radius_m"),
        ({"radius_m": float("nan")}, "radius_m"),
        ({"period_s": 0.0}, "period_s"),
        ({"period_s": -1.0}, "period_s"),
        ({"period_s": float("inf")}, "period_s"),
        ({"center_m": (0.5, 0.0)}, "center_m"),
        ({"center_m": (0.5, float("nan"), 0.2)}, "center_m"),
    ],
)
def test_invalid_paths_are_rejected_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        TaskPath(**kwargs)


def test_two_dimensional_times_are_rejected() -> None:
    with pytest.raises(ValueError, match="t_s"):
        TaskPath().position_m(np.zeros((2, 2)))
