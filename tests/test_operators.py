"""Tests of the synthetic and replayed operators (common/operators.py, DESIGN.md §4)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.operators import (
    Operator,
    OperatorSpec,
    ReplayOperator,
    SubjectiveError,
    SyntheticOperator,
    read_csv,
    write_csv,
)
from common.task import TaskPath

TASK = TaskPath()
FS_HZ = 1000.0


def _times(duration_s: float, fs_hz: float = FS_HZ) -> np.ndarray:
    return np.arange(int(duration_s * fs_hz)) / fs_hz


def _offset(op: SyntheticOperator, t: np.ndarray) -> np.ndarray:
    """Everything the operator adds to the (lagged) task path."""
    return op.positions_m(t) - TASK.position_m(np.maximum(t - op.spec.lag_s, 0.0))


def test_same_seed_same_output_and_different_seeds_differ() -> None:
    t = _times(5.0)
    spec = OperatorSpec(seed=3, tremor_m=1e-4, drift_m=2e-3)
    a = SyntheticOperator(TASK, spec).positions_m(t)
    np.testing.assert_array_equal(a, SyntheticOperator(TASK, spec).positions_m(t))
    b = SyntheticOperator(TASK, OperatorSpec(seed=4, tremor_m=1e-4, drift_m=2e-3)).positions_m(t)
    assert np.max(np.abs(a - b)) > 1e-5


def test_vectorised_equals_scalar() -> None:
    errors = (SubjectiveError(start_s=1.0, duration_s=2.0, amplitude_m=0.03, axis="y"),)
    master = SubjectiveError(start_s=1.5, duration_s=1.0, amplitude_m=0.02)
    op = SyntheticOperator(
        TASK, OperatorSpec(seed=1, lag_s=0.2, drift_m=1e-3, errors=errors), attentive_to=(master,)
    )
    t = np.linspace(-0.5, 4.0, 97)
    vec = op.positions_m(t)
    assert vec.shape == (97, 3)
    scal = np.stack([op.position_m(float(ti)) for ti in t])
    np.testing.assert_allclose(scal, vec, rtol=0, atol=1e-15)
    assert op.position_m(1.7).shape == (3,)
    np.testing.assert_allclose(op.error_offset_m(1.7), op.error_offset_m(np.array([1.7]))[0])


def test_scalar_path_is_bit_for_bit_the_array_sum() -> None:
    """The per-tick Python-float path equals the per-tick numpy form it replaced, exactly (same order)."""
    op = SyntheticOperator(TASK, OperatorSpec(seed=4, lag_s=0.05, drift_m=1e-3))
    for t in np.linspace(0.0, 30.0, 3001).tolist():
        osc = (op._osc_amp * np.sin(op._osc_w * t + op._osc_phase)).sum(axis=1)
        np.testing.assert_array_equal(op.position_m(t), TASK.position_m(max(t - 0.05, 0.0)) + osc)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_tremor_spectrum_peaks_in_the_physiological_band_with_the_requested_rms(seed: int) -> None:
    tremor_m = 1e-4
    op = SyntheticOperator(TASK, OperatorSpec(seed=seed, tremor_m=tremor_m))
    t = _times(120.0)
    tremor = _offset(op, t)
    np.testing.assert_allclose(tremor, op.tremor_m(t), atol=1e-15)
    freqs = np.fft.rfftfreq(t.size, d=1.0 / FS_HZ)
    band = (freqs >= 8.0) & (freqs <= 12.0)
    for axis in range(3):
        power = np.abs(np.fft.rfft(tremor[:, axis])) ** 2
        assert 8.0 <= freqs[np.argmax(power)] <= 12.0
        assert power[band].sum() / power.sum() > 0.99
        rms = np.sqrt(np.mean(tremor[:, axis] ** 2))
        assert rms == pytest.approx(tremor_m, rel=0.1)
    assert np.max(np.abs(tremor)) < 3 * np.sqrt(3) * tremor_m  # bounded: a hand, not a random walk


def test_zero_tremor_follows_the_path_exactly() -> None:
    op = SyntheticOperator(TASK, OperatorSpec(tremor_m=0.0))
    t = _times(10.0, 100.0)
    np.testing.assert_array_equal(op.positions_m(t), TASK.position_m(t))


def test_drift_is_slow_and_bounded() -> None:
    drift_m = 5e-3
    op = SyntheticOperator(TASK, OperatorSpec(seed=9, tremor_m=0.0, drift_m=drift_m))
    t = _times(400.0, 10.0)
    drift = _offset(op, t)
    assert np.max(np.abs(drift)) <= drift_m + 1e-15
    assert np.max(np.abs(drift)) > 0.3 * drift_m
    freqs = np.fft.rfftfreq(t.size, d=0.1)
    for axis in range(3):
        power = np.abs(np.fft.rfft(drift[:, axis] - drift[:, axis].mean())) ** 2
        assert power[freqs <= 0.11].sum() / power.sum() > 0.99


def test_errors_stay_inside_their_windows_with_the_requested_peak() -> None:
    errors = (
        SubjectiveError(start_s=2.0, duration_s=1.5, amplitude_m=0.04, axis="x"),
        SubjectiveError(start_s=6.0, duration_s=2.0, amplitude_m=-0.03, axis="z"),
    )
    op = SyntheticOperator(TASK, OperatorSpec(tremor_m=0.0, errors=errors))
    t = _times(10.0)
    off = _offset(op, t)
    np.testing.assert_allclose(off, op.error_offset_m(t), atol=1e-15)
    assert np.all(off[:, 1] == 0.0)
    for e, axis in ((errors[0], 0), (errors[1], 2)):
        inside = (t >= e.start_s) & (t <= e.end_s)
        other = 2 - axis
        assert np.all(np.abs(off[~inside, axis]) < 1e-15)
        k = np.argmax(np.abs(off[:, axis]))
        assert off[k, axis] == pytest.approx(e.amplitude_m, rel=1e-6)
        assert t[k] == pytest.approx(e.start_s + e.duration_s / 2, abs=1e-3)
        assert np.all(np.abs(off[inside, other]) < 1e-15)
    # C1: the velocity is continuous through the window edges (no jump in the finite differences).
    vel = np.diff(off[:, 0]) * FS_HZ
    assert np.max(np.abs(np.diff(vel))) < 0.04 * (2 * np.pi / 1.5) ** 2 / 2 / FS_HZ * 1.01
    assert op.error_active(2.75) and not op.error_active(1.99) and not op.error_active(4.0)
    assert op.error_active(7.0)


def test_lag_shifts_the_path_and_holds_the_start() -> None:
    lag_s = 0.7
    op = SyntheticOperator(TASK, OperatorSpec(tremor_m=0.0, lag_s=lag_s))
    t = _times(12.0, 100.0)
    pos = op.positions_m(t)
    late = t >= lag_s
    np.testing.assert_allclose(pos[late], TASK.position_m(t[late] - lag_s), atol=1e-15)
    np.testing.assert_allclose(pos[~late], np.broadcast_to(TASK.position_m(0.0), pos[~late].shape))
    assert np.max(np.abs(pos[late] - TASK.position_m(t[late]))) > 0.03  # the lag is visible


def test_attentive_copilot_suppresses_its_errors_only_while_a_master_errs() -> None:
    own = (SubjectiveError(start_s=1.0, duration_s=8.0, amplitude_m=0.05, axis="x"),)
    masters = (
        SubjectiveError(start_s=3.0, duration_s=1.0, amplitude_m=0.04),
        SubjectiveError(start_s=5.5, duration_s=2.0, amplitude_m=-0.04, axis="y"),
    )
    spec = OperatorSpec(seed=2, errors=own)
    careless = SyntheticOperator(TASK, spec)
    attentive = SyntheticOperator(TASK, spec, attentive_to=masters)
    t = _times(10.0)
    e_careless = careless.error_offset_m(t)[:, 0]
    e_attentive = attentive.error_offset_m(t)[:, 0]
    in_master = np.zeros_like(t, dtype=bool)
    plateau = np.zeros_like(t, dtype=bool)
    for m in masters:
        in_master |= m.active(t)
        plateau |= (t >= m.start_s + 0.25) & (t <= m.end_s - 0.25)
    np.testing.assert_array_equal(e_attentive[~in_master], e_careless[~in_master])  # present outside
    assert np.all(e_attentive[plateau] == 0.0) and np.all(e_careless[plateau] > 0.02)  # suppressed inside
    assert np.all(np.abs(e_attentive) <= np.abs(e_careless) + 1e-15)
    # Smooth: no jumps (steps bounded by the careless error's own slope plus the ramp's).
    max_slope_m_s = 0.05 * np.pi / 8.0 + 0.05 * np.pi / (2 * 0.25)
    assert np.max(np.abs(np.diff(e_attentive))) < max_slope_m_s / FS_HZ
    # The rest of the command (path, tremor) is the same operator.
    np.testing.assert_allclose(
        attentive.positions_m(t) - e_attentive[:, None] * [1, 0, 0],
        careless.positions_m(t) - e_careless[:, None] * [1, 0, 0],
        rtol=0,
        atol=1e-15,
    )
    assert careless.error_active(3.5) and not attentive.error_active(3.5)
    assert attentive.error_active(2.0) and attentive.error_active(8.5)


def test_both_operators_satisfy_the_protocol() -> None:
    assert isinstance(SyntheticOperator(TASK, OperatorSpec()), Operator)
    assert isinstance(ReplayOperator(np.array([0.0]), np.zeros((1, 3))), Operator)


def test_replay_csv_round_trip_and_interpolation(tmp_path: Path) -> None:
    op = SyntheticOperator(TASK, OperatorSpec(seed=5, drift_m=1e-3))
    t = _times(3.0, 100.0)
    xyz = op.positions_m(t)
    path = tmp_path / "master1.csv"
    write_csv(path, t, xyz)
    assert path.read_text().splitlines()[0] == "t_s,x_m,y_m,z_m"
    t2, xyz2 = read_csv(path)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(xyz2, xyz)
    replay = ReplayOperator.from_csv(path)
    np.testing.assert_array_equal(replay.positions_m(t), xyz)
    mid = replay.position_m(0.005)
    np.testing.assert_allclose(mid, (xyz[0] + xyz[1]) / 2, atol=1e-15)
    np.testing.assert_array_equal(replay.position_m(-1.0), xyz[0])  # held at the ends
    np.testing.assert_array_equal(replay.position_m(99.0), xyz[-1])
    assert replay.duration_s == pytest.approx(2.99)


def test_replay_interpolates_linearly() -> None:
    replay = ReplayOperator(np.array([0.0, 1.0, 3.0]), np.array([[0, 0, 0], [1, 2, 3], [3, 2, 1]], float))
    np.testing.assert_allclose(replay.position_m(0.25), [0.25, 0.5, 0.75])
    np.testing.assert_allclose(replay.position_m(2.0), [2.0, 2.0, 2.0])
    np.testing.assert_allclose(replay.positions_m(np.array([0.25, 2.0])), [[0.25, 0.5, 0.75], [2, 2, 2]])


def test_csv_with_extra_columns_and_spaces_is_read(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    path.write_text("z_m, t_s, x_m, y_m, note\n3,0,1,2,a\n6,1,4,5,b\n")
    t, xyz = read_csv(path)
    np.testing.assert_array_equal(t, [0.0, 1.0])
    np.testing.assert_array_equal(xyz, [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("t_s,x_m,y_m\n0,1,2\n", "z_m"),
        ("", "missing column"),
        ("t_s,x_m,y_m,z_m\n", "no samples"),
        ("t_s,x_m,y_m,z_m\n0,0,0,0\n1,0,0,0\n1,0,0,0\n", "strictly increase"),
        ("t_s,x_m,y_m,z_m\n0,0,0,0\n2,0,0,0\n1,0,0,0\n", "strictly increase"),
        ("t_s,x_m,y_m,z_m\n0,0,0,0\n1,nan,0,0\n", "NaN"),
        ("t_s,x_m,y_m,z_m\n0,0,0,0\nnan,0,0,0\n", "NaN"),
        ("t_s,x_m,y_m,z_m\n0,0,0,0\n1,abc,0,0\n", ":3"),
        ("t_s,x_m,y_m,z_m\n0,0,0\n", "numbers"),
    ],
)
def test_bad_csvs_are_rejected(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        ReplayOperator.from_csv(path)


def test_bad_replay_arrays_and_writes_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="xyz_m"):
        ReplayOperator(np.array([0.0, 1.0]), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="t_s"):
        ReplayOperator(np.array([]), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="strictly increase"):
        write_csv(tmp_path / "w.csv", np.array([1.0, 0.0]), np.zeros((2, 3)))
    assert not (tmp_path / "w.csv").exists()


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"start_s": 1.0, "duration_s": -1.0, "amplitude_m": 0.1}, "duration_s"),
        ({"start_s": 1.0, "duration_s": 0.0, "amplitude_m": 0.1}, "duration_s"),
        ({"start_s": -1.0, "duration_s": 1.0, "amplitude_m": 0.1}, "start_s"),
        ({"start_s": 1.0, "duration_s": 1.0, "amplitude_m": float("nan")}, "amplitude_m"),
        ({"start_s": 1.0, "duration_s": 1.0, "amplitude_m": 0.1, "axis": "w"}, "axis"),
    ],
)
def test_invalid_errors_are_rejected_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SubjectiveError(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"tremor_m": -1e-4}, "tremor_m"),
        ({"lag_s": -0.1}, "lag_s"),
        ({"drift_m": float("inf")}, "drift_m"),
        ({"seed": -1}, "seed"),
        ({"errors": ({"start_s": 1.0},)}, "errors"),
    ],
)
def test_invalid_specs_are_rejected_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        OperatorSpec(**kwargs)


def test_spec_accepts_a_list_of_errors() -> None:
    e = SubjectiveError(start_s=1.0, duration_s=1.0, amplitude_m=0.01)
    spec = OperatorSpec(errors=[e])  # type: ignore[arg-type]
    assert spec.errors == (e,)
    hash(spec)
