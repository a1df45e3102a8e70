"""What a 1 kHz loop relies on: physics and IK rates derived from the control rate, IK between solves,
decimated Rerun logging, the adaptive spin of the sleep-then-spin wait."""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from common.rerun_log import RunLog
from common.runtime import (
    GIL_SWITCH_INTERVAL_S,
    MAX_BACKLOG,
    REALTIME_FROM_HZ,
    REALTIME_OVERLOAD_S,
    REALTIME_PRIORITY,
    SPIN_MARGIN_NS,
    SPIN_MIN_NS,
    LoopStats,
    StationRuntime,
    clear_realtime_priority,
    realtime_priority_for,
    set_realtime_priority,
    set_timer_slack_ns,
)
from common.signals import SignalLog
from slave_station.config import SlaveConfig
from slave_station.robot import IiwaSim, RobotConfig


@pytest.mark.parametrize(
    "rate_hz, substeps, ik_every",
    [(100.0, 4, 1), (200.0, 2, 2), (500.0, 1, 5), (1000.0, 1, 10), (2000.0, 1, 20)],
)
def test_physics_and_ik_rates_follow_the_control_rate(rate_hz, substeps, ik_every) -> None:
    """100 Hz keeps the paper's setup (4 physics steps a tick, IK every tick); 1 kHz steps the physics
    once a tick (1 ms, finer than 100 Hz's 2.5 ms) and solves IK at 100 Hz."""
    cfg = SlaveConfig(control_dt_s=1.0 / rate_hz)
    assert cfg.physics_substeps == substeps
    assert cfg.ik_every_ticks == ik_every


def _track(every: int, n: int = 1500) -> tuple[np.ndarray, np.ndarray, float]:
    """1 kHz tracking of a fast circle (≈ 0.19 m/s) with a full IK solve every `every` ticks: tracking
    errors, joint target steps, and the largest tilt of the pen from vertical (degrees)."""
    dt = 1e-3
    with IiwaSim(RobotConfig(control_dt_s=dt, substeps=1, ik_every_ticks=every, surface="none")) as sim:
        home = sim.home_tool_pos_m()
        err, dq, tilt_deg = [], [], 0.0
        q_prev = sim.state().joint_pos_rad
        for k in range(n):
            w = 2 * np.pi * 0.3
            target = home + np.array([0.1 * np.sin(w * k * dt), 0.1 * np.cos(w * k * dt) - 0.1, 0.0])
            q_cmd = sim.command(target)
            st = sim.step()
            if k > 300:
                err.append(np.linalg.norm(st.ee_pos_m - target))
                dq.append(np.abs(q_cmd - q_prev).max())
                tilt_deg = max(tilt_deg, float(np.degrees(np.arccos(min(1.0, -sim.tool_rotation()[2, 2])))))
            q_prev = q_cmd
        return np.array(err), np.array(dq), tilt_deg


def test_ik_between_solves_tracks_like_ik_every_tick() -> None:
    """IK at 100 Hz in a 1 kHz loop, the solutions' trend plus a Jacobian correction between solves: the
    tool follows as closely as with a full solve every tick, and the joint targets do not jump at a solve."""
    err_1, dq_1, tilt_1 = _track(1)
    err_10, dq_10, tilt_10 = _track(10)
    assert np.median(err_10) < 1.5 * np.median(err_1) + 5e-6
    assert err_10.max() < 2.0 * err_1.max() + 1e-5
    assert dq_10.max() < 1.5 * dq_1.max()  # no null-space jump when a new solve lands
    assert tilt_10 < 2.0 * tilt_1 + 0.01  # the correction between solves keeps the pen vertical


def test_ik_every_ticks_is_validated() -> None:
    with pytest.raises(ValueError, match="ik_every_ticks"):
        RobotConfig(ik_every_ticks=0)


@pytest.mark.parametrize(
    "control_hz, max_late_ms, expect_hz",
    [
        (1000.0, 0.1, 100.0),
        (1000.0, 2.0, 100.0),
        (100.0, 1.0, 100.0),
        (100.0, 4.0, 100.0),
        (150.0, 1.0, 100.0),
    ],
)
def test_rerun_logging_is_decimated_to_its_max_rate(
    tmp_path: Path, control_hz, max_late_ms, expect_hz
) -> None:
    """At most max_rate_hz logged ticks a second, and at 100 Hz every tick, even when tick times are late
    by up to a few ms (a loaded machine): the schedule is anchored on ideal times, not on the last tick's."""
    viz = RunLog("r", "s", tmp_path / "s.rrd", max_rate_hz=100.0)
    t0, period_ns, n = 1_000_000_000, int(1e9 / control_hz), int(2 * control_hz)  # 2 s
    late = np.random.default_rng(0).integers(0, int(max_late_ms * 1e6), n)
    due = [viz.due(t0 + k * period_ns + int(j)) for k, j in enumerate(late)]
    assert abs(sum(due) - 2 * expect_hz) <= 2
    if control_hz == 100.0:
        assert all(due)
    viz.close()


def test_rerun_due_keys_are_independent(tmp_path: Path) -> None:
    viz = RunLog("r", "s", tmp_path / "s.rrd")
    assert viz.due(10**9, "a") and viz.due(10**9, "b")  # the same time, two keys: both due
    assert not viz.due(10**9 + 1, "a") and not viz.due(10**9 + 1, "b")
    viz.close()
    assert not RunLog("r", "s", None).due(10**9)  # a disabled logger never asks for samples


def _bare_runtime(spin_us: float) -> StationRuntime:
    rt = StationRuntime.__new__(StationRuntime)  # the wait logic alone, no Zenoh session
    rt._arrivals = queue.SimpleQueue()
    rt._quiet_arrivals = deque()
    rt.spin_ns = int(spin_us * 1e3)
    rt.spin_max_ns = rt.spin_ns
    rt._oversleep_ns = []
    rt._running = True
    rt._pieces, rt._encoded = None, []
    return rt


def test_adaptive_spin_follows_the_measured_oversleep() -> None:
    """The spin becomes the oversleep's p99 plus a margin, clamped to [SPIN_MIN_NS, spin_max_ns]."""
    rt = _bare_runtime(150.0)
    rt._oversleep_ns = [40_000] * 99 + [300_000]  # p99 of 100 samples: the 99th smallest
    rt._adapt_spin()
    assert rt.spin_ns == 40_000 + SPIN_MARGIN_NS
    rt._oversleep_ns = [1_000] * 100  # a quiet machine: down to the floor
    rt._adapt_spin()
    assert rt.spin_ns == SPIN_MIN_NS
    rt._oversleep_ns = [10_000_000] * 100  # a starved machine: spinning longer would not help
    rt._adapt_spin()
    assert rt.spin_ns == rt.spin_max_ns
    rt._oversleep_ns = [-1] * 100 + [10_000] * 10  # waits ended by arrivals are no oversleep; too few left
    rt._adapt_spin()
    assert rt.spin_ns == rt.spin_max_ns and rt._oversleep_ns == []


class _NoSession:
    """Just enough of a Zenoh session for `StationRuntime.__init__` with no inputs and no outputs."""

    def liveliness(self):
        return self

    def declare_token(self, key):
        return key

    def declare_subscriber(self, key, handler):  # the t0 announcement's (no --t0-ns)
        return key


class _NoStation:
    role = "slave"


def test_spin_is_at_most_a_tenth_of_the_period() -> None:
    """The constructor caps the spin (default 150 us) at a tenth of the control period."""
    for rate_hz, expect_us in ((100.0, 150.0), (1000.0, 100.0), (2000.0, 50.0)):
        rt = StationRuntime(
            _NoSession(),
            _NoStation(),
            run_id="r",
            station_id="s",
            inputs=[],
            outputs={},
            signals=SignalLog("s"),
            control_dt_s=1.0 / rate_hz,
            duration_s=1.0,
            t0_ns=None,
        )
        assert rt.spin_max_ns == int(expect_us * 1e3), f"{rate_hz} Hz: spin_max_ns {rt.spin_max_ns}"
        assert rt.spin_ns == rt.spin_max_ns  # the spin starts at its maximum


def _policy() -> int:
    """This thread's scheduling policy without the RESET_ON_FORK flag."""
    return os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK


def test_realtime_scheduling_applies_to_the_loop_thread_only() -> None:
    """SCHED_FIFO lands on the calling thread, not on the process's other threads nor on threads it starts
    (RESET_ON_FORK), and is undone; where the machine forbids it the thread stays in SCHED_OTHER."""
    seen: dict[str, int | bool] = {}

    def loop_thread() -> None:
        seen["granted"] = set_realtime_priority(REALTIME_PRIORITY)
        seen["loop"] = _policy()
        seen["loop_priority"] = os.sched_getparam(0).sched_priority
        child = threading.Thread(target=lambda: seen.__setitem__("child", _policy()))
        child.start()
        child.join()
        seen["cleared"] = clear_realtime_priority()
        seen["after"] = _policy()

    t = threading.Thread(target=loop_thread)
    t.start()
    t.join()
    assert _policy() == os.SCHED_OTHER  # this (main) thread never changed
    assert seen["child"] == os.SCHED_OTHER and seen["after"] == os.SCHED_OTHER
    if seen["granted"]:
        assert seen["loop"] == os.SCHED_FIFO and seen["loop_priority"] == REALTIME_PRIORITY
        assert seen["cleared"] is True
    else:
        assert seen["loop"] == os.SCHED_OTHER
    assert set_realtime_priority(0) is False and set_realtime_priority(100) is False  # out of range


class _BusyStation:
    """Steps that busy-wait for the given durations in turn (ms), so the loop is as loaded as asked."""

    def __init__(self, *step_ms: float) -> None:
        self.step_ns = [int(ms * 1e6) for ms in step_ms]
        self.k = 0

    def step(self, now_ns: int, publish) -> None:
        end = time.perf_counter_ns() + self.step_ns[self.k % len(self.step_ns)]
        self.k += 1
        while time.perf_counter_ns() < end:
            pass


class _SimulatedClock:
    """A stand-in for the `time` module in `common.runtime`: time passes only when a step takes it or the
    loop waits, so busy fractions are exact whatever else the machine runs."""

    def __init__(self) -> None:
        self.ns = 1_800_000_000_000_000_000

    def time_ns(self) -> int:
        return self.ns

    perf_counter_ns = thread_time_ns = time_ns

    def monotonic(self) -> float:
        return self.ns * 1e-9

    def sleep(self, s: float) -> None:
        self.ns += int(s * 1e9)

    def wait_until(self, wake_ns: int, spin: bool = True) -> None:  # StationRuntime._wait_until
        self.ns = max(self.ns, wake_ns)


class _SimulatedBusyStation(_BusyStation):
    """`_BusyStation` on a `_SimulatedClock`: each step takes its duration of simulated time."""

    def __init__(self, clock: _SimulatedClock, *step_ms: float) -> None:
        super().__init__(*step_ms)
        self.clock = clock

    def step(self, now_ns: int, publish) -> None:
        self.clock.ns += self.step_ns[self.k % len(self.step_ns)]
        self.k += 1


def _ready_for_loop(rt: StationRuntime, station) -> StationRuntime:
    """A bare runtime with what `_loop` reads: no inputs, no segments, `station` stepped at 1 kHz."""
    rt.stop, rt._inboxes, rt._dropped, rt.run_dir = threading.Event(), [], [], None
    rt.signals, rt.stats, rt.station, rt.station_id = SignalLog("t"), LoopStats(), station, "t"
    rt.period_ns = 1_000_000
    return rt


def _simulated_loop(
    rt: StationRuntime, steps_ms: tuple[float, ...], seconds: float, monkeypatch
) -> StationRuntime:
    """`rt._loop` at 1 kHz for `seconds` of simulated time with busy steps of `steps_ms` in turn."""
    import common.runtime as runtime

    clock = _SimulatedClock()
    monkeypatch.setattr(runtime, "time", clock)
    _ready_for_loop(rt, _SimulatedBusyStation(clock, *steps_ms))
    rt._wait_until = clock.wait_until
    t0 = clock.ns
    rt._loop(t0, t0 + int(seconds * 1e9), None, t0 + 10**12, t0 + 10**12)
    return rt


def _run_loop(steps_ms: tuple[float, ...], seconds: float, *, real: bool, monkeypatch) -> StationRuntime:
    """`_loop` at 1 kHz for `seconds` with busy steps of `steps_ms` in turn: really, in a thread started as a
    FIFO loop (where permitted), or the logic alone on any machine: simulated time, and scheduler calls
    replaced by stand-ins that always succeed."""
    import common.runtime as runtime

    rt = _bare_runtime(100.0)
    if not real:
        monkeypatch.setattr(runtime, "clear_realtime_priority", lambda: True)
        rt._realtime = rt.granted = True
        _simulated_loop(rt, steps_ms, seconds, monkeypatch)
        return rt
    _ready_for_loop(rt, _BusyStation(*steps_ms))

    def loop_thread() -> None:
        rt._realtime = rt.granted = set_realtime_priority(REALTIME_PRIORITY)
        t0 = time.time_ns()
        rt._loop(t0, t0 + int(seconds * 1e9), None, t0 + 10**12, t0 + 10**12)
        rt.policy_after = _policy()
        clear_realtime_priority()

    t = threading.Thread(target=loop_thread)
    t.start()
    t.join()
    return rt


@pytest.mark.parametrize("real", [True, False], ids=["scheduler", "logic"])
@pytest.mark.parametrize(
    ("steps_ms", "leaves"),
    [((1.5,), True), ((1.5, 0.4), True), ((0.3,), False)],
    ids=["always-over", "over-every-other-tick", "light"],
)
def test_a_loop_busy_over_a_window_leaves_realtime_scheduling(steps_ms, leaves, real, monkeypatch) -> None:
    """Steps taking > REALTIME_MAX_BUSY of a REALTIME_OVERLOAD_S window (every tick over, or every other
    one: 95 % busy) put the loop thread back in SCHED_OTHER, once, and the meta says after how many ticks;
    a light loop keeps FIFO. With real=True on a machine that refuses FIFO nothing is ever granted."""
    rt = _run_loop(steps_ms, REALTIME_OVERLOAD_S * 2.5, real=real, monkeypatch=monkeypatch)
    left = rt.signals.meta.get("realtime_left_after_ticks")
    if not rt.granted:  # FIFO refused on this machine: nothing to leave
        assert left is None and rt.policy_after == os.SCHED_OTHER
        return
    if leaves:
        ticks_per_window = REALTIME_OVERLOAD_S * 1e3 / max(1.0, sum(steps_ms) / len(steps_ms))
        assert left is not None and 0.5 * ticks_per_window <= left <= 1.5 * ticks_per_window, left
        assert not rt._realtime and (not real or rt.policy_after == os.SCHED_OTHER)
    else:
        assert left is None and rt._realtime
        assert not real or rt.policy_after == os.SCHED_FIFO


def test_a_refused_leave_is_recorded_and_not_retried(monkeypatch) -> None:
    """Without CAP_SYS_NICE the kernel may refuse to leave FIFO: the loop then says it is still FIFO."""
    import common.runtime as runtime

    calls = []
    rt_refuse = lambda: calls.append(1) or False  # noqa: E731
    monkeypatch.setattr(runtime, "clear_realtime_priority", rt_refuse)
    rt = _bare_runtime(100.0)
    rt._realtime = True
    _simulated_loop(rt, (1.5,), REALTIME_OVERLOAD_S * 3.5, monkeypatch)
    assert calls == [1] and rt._realtime
    assert "realtime_leave_refused_after_ticks" in rt.signals.meta
    assert "realtime_left_after_ticks" not in rt.signals.meta


@pytest.mark.parametrize("enabled_before", [True, False])
def test_run_gives_back_the_collector_and_the_scheduling_when_the_loop_raises(enabled_before: bool) -> None:
    """Automatic collection is off inside the loop and as it was before afterwards, even if a step raised;
    the loop thread is FIFO inside (where permitted) and not after."""
    import gc
    import sys

    rt = _bare_runtime(100.0)
    rt.station, rt._inboxes, rt.on_start, rt.run_dir = _BusyStation(0.1), [], None, None
    rt.signals, rt.duration_ns, rt.period_ns = SignalLog("t"), 10**9, 1_000_000
    rt.low_latency_idle, rt.realtime_priority, rt._realtime = False, REALTIME_PRIORITY, False
    rt._wait_for_t0 = time.time_ns
    inside: dict[str, object] = {}

    def failing_loop(*args) -> None:
        inside["gc"], inside["policy"] = gc.isenabled(), _policy()
        raise RuntimeError("a step failed")

    rt._loop = failing_loop
    switch = sys.getswitchinterval()
    (gc.enable if enabled_before else gc.disable)()
    try:
        with pytest.raises(RuntimeError, match="a step failed"):
            rt.run()
        assert inside["gc"] is False and gc.isenabled() is enabled_before
        granted = rt.signals.meta["realtime_priority"] == REALTIME_PRIORITY
        assert inside["policy"] == (os.SCHED_FIFO if granted else os.SCHED_OTHER)
        assert _policy() == os.SCHED_OTHER and sys.getswitchinterval() == switch
    finally:
        gc.enable()
        gc.unfreeze()


def test_realtime_scheduling_from_the_haptic_rates_up() -> None:
    assert realtime_priority_for(100.0) == 0
    assert realtime_priority_for(max(REALTIME_FROM_HZ, 1000.0)) == REALTIME_PRIORITY


def test_wait_wakes_on_time_and_records_oversleep() -> None:
    set_timer_slack_ns(1)
    rt = _bare_runtime(300.0)  # generous: a loaded CI machine
    late = []
    for _ in range(50):
        wake = time.time_ns() + 2_000_000
        rt._wait_until(wake)
        late.append(time.time_ns() - wake)
    assert np.median(late) < 1_000_000  # functional bound only; the bench measures the jitter
    assert len(rt._oversleep_ns) >= 50  # one timed wait per call, more if a wait ended early


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = _Payload(data)


class _TimedInbox:
    def __init__(self) -> None:
        self.got: list[tuple[bytes, int]] = []

    def push_payload(self, payload: bytes, arrival_ns: int) -> None:
        self.got.append((payload, arrival_ns))


class _Inbox:
    def __init__(self) -> None:
        self.got: list[bytes] = []

    def push_payload(self, payload: bytes, arrival_ns: int) -> None:
        self.got.append(payload)


def test_a_flooded_input_drops_beyond_its_backlog_and_spares_the_others() -> None:
    """A flood on one key fills only that key's backlog; what it drops is counted as `overloaded`."""
    from common.signals import SignalLog

    rt = _bare_runtime(60.0)
    rt._inboxes = [_Inbox(), _Inbox()]
    rt._queued, rt._taken, rt._dropped = [0, 0], [0, 0], [0, 0]
    rt.signals = SignalLog("slave")
    flooded, other = rt._make_callback(0), rt._make_callback(1)
    for _ in range(MAX_BACKLOG + 100):
        flooded(_Sample(b"junk"))
    other(_Sample(b"command"))
    rt._accept(rt._arrivals.get_nowait())  # the loop drains every queued arrival
    assert len(rt._inboxes[0].got) == MAX_BACKLOG and rt._inboxes[1].got == [b"command"]
    rt._count_dropped()
    assert rt.signals.rejected["overloaded"] == 100
    flooded(_Sample(b"after"))  # drained: the key accepts again
    rt._accept(rt._arrivals.get_nowait())
    assert rt._inboxes[0].got[-1] == b"after"


def test_backlog_is_not_capped_before_the_loop_runs_nor_for_the_estop() -> None:
    rt = _bare_runtime(60.0)
    rt._inboxes = [_Inbox(), _Inbox()]
    rt._queued, rt._taken, rt._dropped = [0, 0], [0, 0], [0, 0]
    rt._running = False  # waiting for t0: nothing drains the queue yet, so nothing is an overload
    early = rt._make_callback(0)
    for _ in range(MAX_BACKLOG + 10):
        early(_Sample(b"early"))
    rt._running = True
    estop = rt._make_callback(1, capped=False)
    for _ in range(MAX_BACKLOG + 10):
        estop(_Sample(b"stop"))
    rt._accept(rt._arrivals.get_nowait())
    assert len(rt._inboxes[0].got) == len(rt._inboxes[1].got) == MAX_BACKLOG + 10
    assert rt._dropped == [0, 0]


def test_environment_numbers_fall_back_with_a_warning(monkeypatch, caplog) -> None:
    from common.runtime import _env_number

    monkeypatch.setenv("TELEOP_TEST_N", "inf")
    assert _env_number("TELEOP_TEST_N", 500.0) == float("inf")  # `inf` turns a rate threshold off
    for bad in ("abc", "100", "nan"):
        monkeypatch.setenv("TELEOP_TEST_N", bad)
        assert _env_number("TELEOP_TEST_N", 50, 1, 99) == 50
    assert caplog.text.count("TELEOP_TEST_N") == 3
    monkeypatch.delenv("TELEOP_TEST_N")
    assert _env_number("TELEOP_TEST_N", 7.0) == 7.0


def test_arrivals_on_a_delayed_link_wake_no_one_and_keep_their_arrival_time() -> None:
    """A quiet input's payload is not put on the queue the loop waits on; the loop feeds it at its next
    wake with the arrival time stamped by the callback (so the link releases it at arrival + delay), and
    its backlog is capped like any other input's."""
    rt = _bare_runtime(60.0)
    rt._inboxes = [_TimedInbox(), _TimedInbox()]
    rt._queued, rt._taken, rt._dropped = [0, 0], [0, 0], [0, 0]
    delayed, prompt = rt._make_callback(0, quiet=True), rt._make_callback(1)
    before = time.time_ns()
    delayed(_Sample(b"command"))
    assert rt._arrivals.empty() and rt._inboxes[0].got == []  # nothing woke, nothing fed yet
    prompt(_Sample(b"copilot"))
    assert rt._arrivals.qsize() == 1  # a prompt input still wakes the loop
    time.sleep(0.002)
    rt._feed_quiet()
    ((payload, arrival_ns),) = rt._inboxes[0].got
    assert payload == b"command" and before <= arrival_ns < before + 2_000_000  # stamped on arrival
    for _ in range(MAX_BACKLOG + 5):
        delayed(_Sample(b"flood"))
    assert rt._dropped[0] == 5
    rt._feed_quiet()
    assert len(rt._inboxes[0].got) == 1 + MAX_BACKLOG and not rt._quiet_arrivals


def test_only_links_that_hold_two_periods_are_quiet() -> None:
    from common import keys
    from common.assembly import station_inputs
    from common.inbox import Inbox
    from common.link import LinkConfig, LinkEvent
    from common.messages import MasterCommand
    from common.runtime import quiet_input_flags
    from common.scenario import load_scenario

    assert LinkConfig(delay_s=0.5).min_delay_s == 0.5
    assert LinkConfig(delay_s=0.5, jitter_s=0.1, loss=0.2).min_delay_s == 0.5  # these only add
    assert LinkConfig(delay_s=0.5, events=(LinkEvent(1.0, "delay", delay_s=0.001),)).min_delay_s == 0.001

    def inbox(delay_s: float) -> Inbox:
        return Inbox("x", MasterCommand, LinkConfig(delay_s=delay_s), SignalLog("slave"))

    estop = keys.estop("r")
    two_periods = [("a", inbox(0.002)), ("b", inbox(0.0019)), (estop, inbox(0.5))]
    assert quiet_input_flags(two_periods, 0.001, estop) == [True, False, False]  # never the e-stop
    s = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "triple_pilot.toml")
    delayed = {"slave": "MasterCommand", "master": "SlaveState", "copilot": None}
    for role, expected in delayed.items():
        for rate_hz in (100.0, 1000.0):
            inputs = station_inputs(role, s, "r", SignalLog(role))
            flags = quiet_input_flags(inputs, 1.0 / rate_hz, estop)
            # the 0.5 s master<->slave link; the co-pilot's LAN link and the e-stop wake the loop
            assert flags == [inbox.expected.__name__ == expected for _, inbox in inputs], (role, rate_hz)
    slave_inputs = station_inputs("slave", s, "r", SignalLog("slave"))
    assert not any(quiet_input_flags(slave_inputs, 0.5, estop))  # a 2 Hz loop: 0.5 s is one period


class _RecordingStation:
    role, epoch, viz = "slave", 1, None

    def __init__(self) -> None:
        self.t0_ns = 0
        self.got: list[tuple[str, int, int, int]] = []  # (station, seq, time passed, handover time)
        self.k = 0

    def receive(self, msg, now_ns: int) -> None:
        self.got.append((msg.station, msg.seq, now_ns, time.time_ns()))

    def step(self, now_ns: int, publish) -> None:
        self.k += 1
        if self.k % 5 == 0:  # every fifth step overruns the 1 ms period
            end = time.perf_counter_ns() + 1_500_000
            while time.perf_counter_ns() < end:
                pass


def _late_releases_ms(quiet: bool, delay_s: float = 0.5, n: int = 600) -> tuple[list[float], list[int]]:
    """Run the real `_loop` of a bare runtime at 1 kHz with one input (quiet or waking) receiving n
    messages 1 ms apart from 0.4 s before t0 on (the first release comes after t0, so before t0 only the
    input's own arrivals could wake the loop); every fifth step overruns. Returns each release's lateness
    after arrival + delay (ms), measured at its handover to the station, and the input's drop count. The
    time passed to `receive` is the release time itself: the callback's arrival stamp plus the delay."""
    from common.inbox import Inbox, stamp_and_encode
    from common.link import LinkConfig
    from common.messages import MasterCommand, StreamGuard
    from common.runtime import LoopStats

    rt = _bare_runtime(60.0)
    rt.period_ns = 1_000_000
    rt.stop, rt.stats, rt.run_dir, rt._realtime = threading.Event(), LoopStats(), None, False
    rt.station_id = "s"
    rt.signals = SignalLog("slave")
    rt.station = station = _RecordingStation()
    stamped: dict[int, int] = {}  # seq -> the arrival time the callback stamped (the link's input)

    class StampedInbox(Inbox):
        def push_payload(self, payload: bytes, arrival_ns: int):
            msg = super().push_payload(payload, arrival_ns)
            if msg is not None:
                stamped[msg.seq] = arrival_ns
            return msg

    # confirm_run 1: every message counts at once, so each one's release can be checked (test_messages
    # covers the confirmation of a stream)
    guard = StreamGuard({"m"}, confirm_run=1)
    rt._inboxes = [StampedInbox("in", MasterCommand, LinkConfig(delay_s=delay_s), rt.signals, guard=guard)]
    rt._queued, rt._taken, rt._dropped = [0], [0], [0]
    callback = rt._make_callback(0, quiet=quiet)
    t0 = time.time_ns() + 400_000_000  # ~0.4 s of arrivals before t0: more than MAX_BACKLOG
    rt._inboxes[0].set_t0_ns(t0)
    arrivals: list[int] = []
    state = [[0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]

    def feed() -> None:
        for k in range(n):
            msg = MasterCommand(
                station="m", epoch=1, seq=k, send_ns=0, state_m=state, n_operators=1, sample_ns=0
            )
            arrivals.append(time.time_ns())
            callback(_Sample(stamp_and_encode(msg, arrivals[-1])))
            time.sleep(0.001)
        time.sleep(delay_s + 0.1)  # the last release is due delay_s after the last arrival
        rt.stop.set()

    feeder = threading.Thread(target=feed)
    feeder.start()
    # The loop ends once everything is due (the feeder takes ~0.75 s, longer on a loaded machine).
    rt._loop(t0, t0 + 10**10, None, t0, t0 + 10**12)
    feeder.join()
    assert not rt.signals.rejected.get("decode") and [seq for _, seq, _, _ in station.got] == sorted(
        seq for _, seq, _, _ in station.got
    )
    delay_ns = int(round(delay_s * 1e9))
    off = [(seq, t - stamped[seq] - delay_ns) for _, seq, t, _ in station.got if t != stamped[seq] + delay_ns]
    assert not off, f"{len(off)} not received at their release time (seq, ns after it): {off[:3]}"
    return [(h - arrivals[seq]) * 1e-6 - delay_s * 1e3 for _, seq, _, h in station.got], rt._dropped


def test_a_quiet_input_is_released_like_a_waking_one_before_t0_and_through_overruns() -> None:
    """The loop feeds quiet arrivals at least once a period, also while it waits for t0: with the same
    link and the same arrivals, a quiet input sees the same releases as a waking one and drops nothing
    (with the loop asleep until t0, the ~370 arrivals before it piled up unfed and ~100 were dropped)."""
    waking, waking_dropped = _late_releases_ms(quiet=False)
    quiet, quiet_dropped = _late_releases_ms(quiet=True)
    assert waking_dropped == quiet_dropped == [0]
    assert len(quiet) == len(waking) == 600
    assert min(quiet) >= 0.0  # never before arrival + delay
    # As late as the waking input, up to scheduling noise: the median catches a quiet input fed late as a
    # rule; the p95 bound is loose because on a loaded machine it differed by 7 ms between two runs.
    assert np.median(quiet) <= np.median(waking) + 2.0
    assert np.percentile(quiet, 95) <= np.percentile(waking, 95) + 20.0


class _LongStepStation:
    """On a simulated clock: a master command arrives (via the runtime's callback) as the first step starts;
    the steps take 1 ms, but the third one takes 15 ms, so the command's release falls inside it."""

    role, epoch, viz = "slave", 1, None

    def __init__(self, clock: _SimulatedClock, callback, payload: bytes) -> None:
        self.clock, self.callback, self.payload = clock, callback, payload
        self.got: list[tuple[int, int, int]] = []  # (seq, time passed, handover time)
        self.k = 0

    def receive(self, msg, now_ns: int) -> None:
        self.got.append((msg.seq, now_ns, self.clock.time_ns()))

    def step(self, now_ns: int, publish) -> None:
        if self.k == 0:
            self.callback(_Sample(self.payload))  # stamped with the simulated clock's now
        self.clock.ns += 15_000_000 if self.k == 2 else 1_000_000
        self.k += 1


def test_a_message_released_during_a_step_is_received_at_its_release_time(monkeypatch) -> None:
    """100 Hz, a 25 ms link: a command arriving at t0 is released at t0 + 25 ms, inside the step that runs
    from t0 + 20 ms to t0 + 35 ms. The loop hands it over after that step, at t0 + 35 ms, but the station
    receives it with its release time, as the offline runner delivers it: the wait for the step in progress
    is not link delay (DESIGN.md §1), so the measured forward delay is the link's 25 ms, not 35 ms."""
    import common.runtime as runtime
    from common.inbox import Inbox, stamp_and_encode
    from common.link import LinkConfig
    from common.messages import MasterCommand, StreamGuard

    clock = _SimulatedClock()
    monkeypatch.setattr(runtime, "time", clock)
    t0 = clock.ns
    rt = _bare_runtime(60.0)
    rt.stop, rt.run_dir, rt._realtime = threading.Event(), None, False
    rt.signals, rt.stats, rt.station_id = SignalLog("slave"), LoopStats(), "s"
    rt.period_ns = 10_000_000
    guard = StreamGuard({"m"}, confirm_run=1)  # this one message counts at once
    rt._inboxes = [Inbox("in", MasterCommand, LinkConfig(delay_s=0.025), rt.signals, guard=guard)]
    rt._inboxes[0].set_t0_ns(t0)
    rt._queued, rt._taken, rt._dropped = [0], [0], [0]
    rt._wait_until = clock.wait_until
    state = [[0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]
    msg = MasterCommand(station="m", epoch=1, seq=0, send_ns=0, state_m=state, n_operators=1, sample_ns=t0)
    callback = rt._make_callback(0, quiet=True)  # 2.5 periods: a quiet input, fed at the next wake
    rt.station = station = _LongStepStation(clock, callback, stamp_and_encode(msg, t0))
    rt._loop(t0, t0 + 60_000_000, None, t0 + 10**12, t0 + 10**12)
    assert station.got == [(0, t0 + 25_000_000, t0 + 35_000_000)]


class _SignalsStation(_BusyStation):
    """A busy step that also records 14 signals a tick, as a 1 kHz slave does."""

    def __init__(self, signals: SignalLog, step_ms: float) -> None:
        super().__init__(step_ms)
        self.signals = signals

    def step(self, now_ns: int, publish) -> None:
        for j in range(14):
            self.signals.record(f"s{j}", now_ns, np.full(9 if j % 2 else 3, float(self.k)))
        super().step(now_ns, publish)


@pytest.mark.parametrize("step_ms", [0.3, 0.85])
def test_segments_are_encoded_within_their_second_even_without_slack(tmp_path, step_ms) -> None:
    """The loop encodes each 1 s signal segment itself, piece by piece, for a bounded time after every
    step. With steps of 0.85 ms at 1 kHz there is no 0.3 ms slack, yet none is finished in one go on a
    boundary tick, every segment is on disk within two seconds of being taken (within 0.9 s with slack;
    a killed station then loses up to ~3 s: the segment plus its encoding), and the segments read back
    as everything recorded up to the last one."""
    from common.signals import read_signals

    rt = _bare_runtime(100.0)
    rt.stop, rt._inboxes, rt._dropped, rt.run_dir = threading.Event(), [], [], tmp_path
    rt.signals, rt.stats, rt.station_id = SignalLog("slave"), LoopStats(), "slave"
    rt.station = _SignalsStation(rt.signals, step_ms)
    rt.period_ns, rt._realtime, rt._segments = 1_000_000, False, queue.SimpleQueue()
    writer = threading.Thread(target=rt._write_segments)
    writer.start()
    t0 = time.time_ns()
    switch_interval_s = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)  # as `run` sets it around the loop
    try:
        rt._loop(t0, t0 + int(3.5e9), writer, t0 + 10**12, t0 + int(1e9))  # joins the writer
    finally:
        sys.setswitchinterval(switch_interval_s)
    # When each file was written: its mtime. A watcher thread polling for the files competed for the GIL
    # with the busy loop, so it could see a file late (a fresh clone failed at 1.50 s against 1.5).
    parts = tmp_path / "signals" / "slave.parts"
    written_ns = {int(f.stem): f.stat().st_mtime_ns for f in parts.glob("*.json")}
    assert "segments_finished_at_once" not in rt.signals.meta
    assert sorted(written_ns)[:3] == [0, 1, 2]
    # Segment k is taken at t0 + (k + 1) s. Segment 2 has only the half second to the end of the loop (then
    # the loop finishes it), so only 0 and 1 have their whole next second to be timed against.
    # With slack the loop encodes a segment early in its second (before the pieces, it was finished at
    # once on the next boundary, ~1.0 s late). Without slack a slow machine encodes at most a piece a step
    # and its steps may fall to every other tick: then a segment can take its whole second (1.04 s seen by
    # the watcher in a fresh clone, 1.80 s once in a full-suite run here); finishing at once is what
    # `segments_finished_at_once` catches. Without slack the bound is that the writer keeps up: each segment
    # is on disk before the one after next is taken. Both bounds count the loop's own steps (a second is
    # 1000 at 1 kHz), not wall time: on a busy machine the loop runs fewer steps a second, and each step
    # encodes for the same budget.
    t_steps = rt.signals.signals["loop"].t_ns
    for index in (0, 1):
        taken_ns = t0 + (index + 1) * 10**9
        steps = int(((t_steps >= taken_ns) & (t_steps <= written_ns[index])).sum())
        late_s = (written_ns[index] - taken_ns) * 1e-9
        assert steps < (900 if step_ms < 0.5 else 2000), (index, steps, late_s)
    got = read_signals(tmp_path)["slave"]  # three whole segments (the last half second is in none)
    for name, sig in rt.signals.signals.items():
        t, v = got.get(name)
        n = len(t)
        assert abs(n - int((sig.t_ns < t0 + int(3e9)).sum())) <= 1  # cut at the step ending second 3
        assert np.array_equal(t, sig.t_ns[:n]) and np.array_equal(v, sig.values[:n])


def test_a_segment_that_cannot_be_encoded_is_dropped_and_counted_not_fatal() -> None:
    """Something in a segment msgspec cannot encode: the loop logs it, counts it and goes on."""

    def pieces():
        yield b"{"
        raise TypeError("Encoding objects of type set is unsupported")

    rt = _bare_runtime(100.0)
    rt.signals = SignalLog("t")
    rt._pieces, rt._encoded = pieces(), []
    rt._encode_piece()
    rt._encode_piece()
    assert rt._pieces is None and rt._encoded == [] and rt.signals.meta["segments_failed"] == 1
