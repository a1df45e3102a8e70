"""Slave safety logic: staleness by timestamp and arrival, fail-over table, hold, re-acquisition, force."""

import numpy as np
import pytest

from common.safety import (
    Authority,
    EstopLatch,
    MotionGovernor,
    SafetyLimits,
    SourceMonitor,
    choose_authority,
    derive_stale_after_s,
)

S = 1_000_000_000
T0 = 100 * S


def test_staleness_is_judged_by_timestamp_not_arrival():
    lim = SafetyLimits(stale_after_s=0.8, watchdog_timeout_ms=200)
    m = SourceMonitor(lim)
    assert not m.fresh(T0)  # nothing yet
    assert m.consumed(stamp_ns=T0 - int(0.5 * S), now_ns=T0)  # 0.5 s old on a 0.5 s link: fresh
    assert m.fresh(T0 + int(0.1 * S))
    # a replayed / long-held command arrives now but was sent 2 s ago: stale, not executed
    assert not m.consumed(stamp_ns=T0 - 2 * S, now_ns=T0 + int(0.05 * S))
    # no fresh command for longer than the watchdog: not fresh any more
    assert not m.fresh(T0 + int(0.25 * S))


def test_the_latest_command_goes_stale_by_its_own_timestamp_before_the_watchdog():
    """Consumed 0.75 s old (stale_after 0.8 s): fresh for 50 ms more, then stale by its send time while
    the 200 ms watchdog has not fired."""
    m = SourceMonitor(SafetyLimits(stale_after_s=0.8, watchdog_timeout_ms=200))
    assert m.consumed(stamp_ns=T0 - int(0.75 * S), now_ns=T0)
    assert m.fresh(T0 + int(0.04 * S))
    assert not m.fresh(T0 + int(0.06 * S))
    assert not m.fresh(T0 + int(0.15 * S))  # the watchdog alone would still say fresh here


def test_a_command_released_before_the_last_one_does_not_move_the_watchdog_back():
    """Commands are consumed at their link release time, which a short udp link need not deliver in order:
    the watchdog counts from the latest release, not from the one handed over last."""
    m = SourceMonitor(SafetyLimits(stale_after_s=0.8, watchdog_timeout_ms=200))
    assert m.consumed(stamp_ns=T0, now_ns=T0 + int(0.1 * S))
    assert m.consumed(stamp_ns=T0, now_ns=T0 + int(0.02 * S))  # handed over later, released earlier
    assert m.last_fresh_ns == T0 + int(0.1 * S)
    assert m.fresh(T0 + int(0.25 * S))  # 150 ms after the latest release; 230 ms after the earlier one


def test_a_servo_style_threshold_would_hold_forever_on_our_link():
    m = SourceMonitor(SafetyLimits(stale_after_s=0.1))
    assert not m.consumed(stamp_ns=T0 - int(0.5 * S), now_ns=T0)


def test_liveliness_loss_means_not_fresh():
    m = SourceMonitor(SafetyLimits())
    m.consumed(T0, T0)
    m.present = False
    assert not m.fresh(T0)


def test_derive_stale_after_from_measured_ages():
    ages = np.full(1000, 0.502)
    ages[-5:] = 0.56  # the slowest 0.5 %: above the p99, so they must not set the threshold
    assert derive_stale_after_s(ages) == pytest.approx(0.502 + 0.25, abs=1e-9)  # the max would give 0.81
    assert derive_stale_after_s(np.array([0.001]), margin_s=0.0) == 0.1
    with pytest.raises(ValueError):
        derive_stale_after_s(np.array([]))


@pytest.mark.parametrize(
    "master, copilot, enabled, takeover, estop, expected",
    [
        (True, True, True, True, False, Authority.BLEND),
        (True, False, True, True, False, Authority.MASTER_ONLY),
        (True, True, False, True, False, Authority.MASTER_ONLY),
        (False, True, True, True, False, Authority.COPILOT_ONLY),
        (False, True, True, False, False, Authority.HOLD),
        (False, False, True, True, False, Authority.HOLD),
        (True, True, True, True, True, Authority.ESTOP),
    ],
)
def test_fail_over_table(master, copilot, enabled, takeover, estop, expected):
    assert (
        choose_authority(master, copilot, copilot_enabled=enabled, takeover=takeover, estop=estop) == expected
    )


def test_hold_decelerates_to_standstill_and_keeps_position():
    lim = SafetyLimits(max_ee_speed_m_s=0.25, hold_decel_m_s2=2.0)
    g = MotionGovernor(lim)
    g.reset(np.zeros(3))
    dt = 0.01
    for k in range(50):  # moving at 0.1 m/s along x
        g.step(np.array([0.1 * dt * (k + 1), 0, 0]), hold=False, dt_s=dt)
    assert np.linalg.norm(g.v_m_s) == pytest.approx(0.1, rel=1e-6)
    xs = [g.step(None, hold=True, dt_s=dt) for _ in range(30)]
    speeds = np.linalg.norm(np.diff(xs, axis=0), axis=1) / dt
    assert np.all(np.diff(speeds) <= 1e-12)  # monotone deceleration, no jump
    assert speeds[-1] == 0.0 and np.allclose(xs[-1], xs[-5])
    stop_distance = xs[-1][0] - 0.1 * 0.5
    assert stop_distance == pytest.approx(0.1**2 / (2 * 2.0), abs=2e-3)  # v²/2a


def test_reacquisition_is_rate_limited_then_normal():
    lim = SafetyLimits(reacquire_speed_m_s=0.05, max_ee_speed_m_s=0.25)
    g = MotionGovernor(lim)
    g.reset(np.zeros(3))
    g.step(None, hold=True, dt_s=0.01)
    target = np.array([0.02, 0.0, 0.0])  # the command moved on during the hold
    xs = [g.step(target, hold=False, dt_s=0.01) for _ in range(60)]
    steps = np.linalg.norm(np.diff(np.vstack([np.zeros(3), xs]), axis=0), axis=1)
    assert np.max(steps) <= 0.05 * 0.01 + 1e-12
    assert np.allclose(xs[-1], target) and not g.reacquiring


def test_reacquisition_catches_up_with_a_command_moving_faster_than_the_approach_speed():
    """After a hold the command moves on at 0.1 m/s, twice the 0.05 m/s approach speed: the target closes
    in at the approach speed relative to the command (a fixed 0.05 m/s cap would fall further behind for
    ever), without a jump, and then runs normally."""
    lim = SafetyLimits(reacquire_speed_m_s=0.05, max_ee_speed_m_s=0.25)
    g = MotionGovernor(lim)
    g.reset(np.zeros(3))
    dt, v_cmd = 0.01, 0.1
    g.step(None, hold=True, dt_s=dt)
    xs, x_cmd = [np.zeros(3)], np.array([0.02, 0.0, 0.0])  # 2 cm ahead when commands resume
    for _ in range(300):
        x_cmd = x_cmd + np.array([v_cmd * dt, 0.0, 0.0])
        xs.append(g.step(x_cmd, hold=False, dt_s=dt, command_speed_m_s=v_cmd))
        if not g.reacquiring:
            break
    assert not g.reacquiring, f"still re-acquiring after 3 s, {(x_cmd - xs[-1])[0] * 1e3:.1f} mm behind"
    steps = np.linalg.norm(np.diff(np.vstack(xs), axis=0), axis=1)
    assert np.max(steps) <= (v_cmd + 0.05) * dt + 1e-12
    assert len(xs) - 1 < 0.02 / 0.05 / dt + 60  # 0.4 s at the relative speed, plus the acceleration ramp
    assert np.linalg.norm(x_cmd - xs[-1]) < 1e-3


@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_reacquisition_onto_a_moving_command_nearby_ramps_from_rest(dt):
    """Resuming from rest onto a command that starts at the held point and moves at 0.2 m/s: its next
    point is within a tick's reach at the cap, yet the speed still ramps at max_ee_accel_m_s2 (no one-tick
    leap to 0.2 m/s), and the re-acquisition ends once it has caught up. An untrusted command speed cannot
    lift the cap."""
    lim = SafetyLimits(reacquire_speed_m_s=0.05, max_ee_speed_m_s=0.25, max_ee_accel_m_s2=2.5)
    g = MotionGovernor(lim)
    g.reset(np.zeros(3))
    g.step(None, hold=True, dt_s=dt)
    x_cmd, xs = np.zeros(3), [np.zeros(3)]
    for _ in range(int(1.0 / dt)):
        x_cmd = x_cmd + np.array([0.2 * dt, 0.0, 0.0])
        xs.append(g.step(x_cmd, hold=False, dt_s=dt, command_speed_m_s=0.2))
        if not g.reacquiring:
            break
    v = np.linalg.norm(np.diff(np.vstack(xs), axis=0), axis=1) / dt
    assert v[0] <= 2.5 * dt + 1e-9 and np.all(np.diff(v) <= 2.5 * dt + 1e-9)
    assert not g.reacquiring and np.linalg.norm(x_cmd - xs[-1]) < 2e-3
    for bad in (float("nan"), float("inf"), -5.0, 1e300):
        h = MotionGovernor(lim)
        h.reset(np.zeros(3))
        h.step(None, hold=True, dt_s=0.01)
        for _ in range(100):
            x = h.step(np.array([1.0, 0.0, 0.0]), hold=False, dt_s=0.01, command_speed_m_s=bad)
        assert x[0] <= 0.25 * 1.0 + 1e-9  # never beyond the normal speed limit


def test_a_resumption_after_a_short_hold_starts_at_the_approach_speed():
    """Held for one tick while moving at the task's 0.06 m/s (still decelerating), then a command moving at
    0.2 m/s: the first resumed step is at most reacquire_speed_m_s, as after any hold."""
    lim = SafetyLimits(reacquire_speed_m_s=0.05, max_ee_speed_m_s=0.25, max_ee_accel_m_s2=2.5)
    g = MotionGovernor(lim)
    g.reset(np.zeros(3))
    dt, x = 0.01, np.zeros(3)
    for _ in range(30):  # running at 0.06 m/s
        x = x + np.array([0.06 * dt, 0.0, 0.0])
        g.step(x, hold=False, dt_s=dt)
    before = g.step(None, hold=True, dt_s=dt)  # one tick of hold: 0.06 → 0.04 m/s
    x = x + np.array([0.4 * dt, 0.0, 0.0])
    after = g.step(x + np.array([0.2 * dt, 0.0, 0.0]), hold=False, dt_s=dt, command_speed_m_s=0.2)
    assert np.linalg.norm(after - before) <= 0.05 * dt + 1e-12


def test_speed_limit_and_force_limit():
    # the acceleration bound is tested on its own below; here it is out of the way
    g = MotionGovernor(SafetyLimits(max_ee_speed_m_s=0.25, max_force_n=10.0, max_ee_accel_m_s2=1e6))
    g.reset(np.zeros(3))
    x = g.step(np.array([1.0, 0, 0]), hold=False, dt_s=0.01)
    assert np.linalg.norm(x) == pytest.approx(0.0025)
    g.reset(np.zeros(3))
    x = g.step(np.array([0.001, 0, -0.001]), hold=False, dt_s=0.01, force_n=np.array([0, 0, 12.0]))
    assert x[2] == 0.0 and x[0] == pytest.approx(0.001)  # slides, does not press further
    x = g.step(np.array([0.001, 0, 0.002]), hold=False, dt_s=0.01, force_n=np.array([0, 0, 12.0]))
    assert x[2] > 0.0  # lifting off is allowed


def test_limits_validated():
    with pytest.raises(ValueError, match="stale_after_s"):
        SafetyLimits(stale_after_s=0.0)


def test_estop_latches_until_an_explicit_reset():
    e = EstopLatch()
    e.update(True, "copilot", "button")
    e.update(True, "master")
    assert e.engaged and e.by == "copilot"
    e.update(False, "master")
    assert not e.engaged and e.by is None


def test_acceleration_is_bounded_from_standstill():
    g = MotionGovernor(SafetyLimits(max_ee_speed_m_s=0.25, max_ee_accel_m_s2=2.5))
    g.reset(np.zeros(3))
    xs = [g.step(np.array([1.0, 0, 0]), hold=False, dt_s=0.01) for _ in range(30)]
    v = np.diff(np.vstack([np.zeros(3), xs])[:, 0]) / 0.01
    assert v[0] == pytest.approx(0.025) and np.all(np.diff(v) <= 2.5 * 0.01 + 1e-12)
    assert v[-1] == pytest.approx(0.25)  # then cruises at the speed limit


def test_a_master_command_is_as_old_as_its_sample_not_its_publish():
    """Freshness of a master command counts from its sample time (the master's tick it belongs to): one
    sampled 0.85 s ago but published 0.1 s later is stale at stale_after 0.8 s; without a sample time
    (0) its send time counts."""
    from common.messages import MasterCommand
    from common.signals import SignalLog
    from slave_station.safety_layer import SlaveSafety

    def cmd(sample_ns: int, send_ns: int) -> MasterCommand:
        state = [[0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]
        return MasterCommand(station="m", epoch=1, seq=0, send_ns=send_ns, sample_ns=sample_ns,
                             state_m=state, n_operators=1)  # fmt: skip

    lim = SafetyLimits(stale_after_s=0.8, watchdog_timeout_ms=200)
    safety = SlaveSafety(lim, copilot_enabled=False, home_m=np.zeros(3), signals=SignalLog("slave"))
    now = T0
    assert not safety.accept(cmd(now - int(0.85 * S), now - int(0.75 * S)), now)
    assert safety.accept(cmd(0, now - int(0.75 * S)), now)
    assert safety.accept(cmd(now - int(0.79 * S), now - int(0.75 * S)), now)
