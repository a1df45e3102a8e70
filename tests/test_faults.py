"""Fault injection on a real distributed run: router + the three station processes, faults from outside.

Each test starts an in-process Zenoh router on its own free port and the stations as `python -m
<role>_station` processes (as compose runs them), without `--t0-ns`: the master announces t0 once all are
alive, and the test's phases count from the t0 the stations log when running (tests/harness.py). Faults:
SIGSTOP/SIGCONT and SIGKILL of a station (and a restart with a new boot epoch), a lossy jittery link from
the scenario's [link], and an emergency stop published from the test's own Zenoh client session. Results
come from the slave's recorded signals; measured figures are printed (`pytest -s`) and collected in
`$TELEOP_FAULT_FIGURES` (default `<tmp>/teleop_fault_figures.json`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from harness import sleep_until_ns, wait_running

from common import keys
from common.assembly import task_path
from common.inbox import stamp_and_encode
from common.messages import EmergencyStop, decode
from common.safety import SafetyLimits
from common.scenario import SURFACE_TOP_Z_M, load_scenario
from common.signals import read_signals
from common.zenoh_net import client_config, free_tcp_endpoint, router_config, wait_for_port

ROOT = Path(__file__).resolve().parent.parent
BASE_SCENARIO = ROOT / "scenarios" / "triple_pilot.toml"
DT_S = 0.01  # the scenario's control period (100 Hz)
DELIVERY_BOUND_S = 0.5  # a message on the un-delayed estop key is consumed within this of its publish
TRACKING_SLACK_M = 0.005  # the tool's lag behind its target, on top of a motion bound
BLEND, MASTER_ONLY, COPILOT_ONLY, HOLD, ESTOP = 0.0, 1.0, 2.0, 3.0, 4.0
LIMITS = SafetyLimits()  # the scenario defaults the tests rely on (triple_pilot sets no [safety])
WATCHDOG_NS = int(LIMITS.watchdog_timeout_ms * 1e6)
FIGURES = Path(
    os.environ.get("TELEOP_FAULT_FIGURES", Path(tempfile.gettempdir()) / "teleop_fault_figures.json")
)


def record_figure(test: str, fault: str, outcome: str, **figures: float) -> None:
    """Print a measured row and merge it into the figures file (one row per test and fault)."""
    rounded = {k: round(float(v), 4) for k, v in figures.items()}
    print(f"\n[fault figures] {test} | {fault} | {outcome} | {rounded}")
    rows = json.loads(FIGURES.read_text()) if FIGURES.exists() else []
    rows = [r for r in rows if (r["test"], r["fault"]) != (test, fault)]
    rows.append({"test": test, "fault": fault, "outcome": outcome, "figures": rounded})
    FIGURES.write_text(json.dumps(rows, indent=1))


class Run:
    """A router in this process and station processes on a fresh port; the master makes t0 once all are
    alive, and `check_started` learns it from their running lines (a station spawned later gets it)."""

    def __init__(self, tmp_path: Path, run_id: str, duration_s: float, extra_toml: str = "", link: str = ""):
        text = BASE_SCENARIO.read_text()
        if link:
            text = text.replace("[link]\n", f"[link]\n{link}\n", 1)
        self.scenario = tmp_path / "scenario.toml"
        self.scenario.write_text(text + "\n" + extra_toml)
        self.tmp = tmp_path
        self.out = tmp_path / "run"
        self.run_id = run_id
        self.duration_s = duration_s
        self.ep = free_tcp_endpoint()
        self.router = self.open_router()
        self.t0_ns: int | None = None
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        for role in ("slave", "copilot", "master"):
            self.spawn(role)

    def open_router(self):
        """The run's router: a Zenoh session in router mode in this process (anything with `close()`)."""
        return zenoh.open(router_config(self.ep))

    def spawn(self, role: str, name: str | None = None, out: Path | None = None) -> subprocess.Popen:
        name = name or role
        cmd = [
            sys.executable,
            "-m",
            f"{role}_station",
            "--scenario",
            str(self.scenario),
            "--router",
            self.ep,
            "--out",
            str(out or self.out),
            "--run-id",
            self.run_id,
            "--duration",
            str(self.duration_s),
            "--no-rerun",
        ]
        if self.t0_ns is not None:  # a station (re)started after t0 joins the run's grid
            cmd += ["--t0-ns", str(self.t0_ns)]
        self.logs[name] = self.tmp / f"{name}.log"
        env = os.environ | {"PYTHONUNBUFFERED": "1"}
        with self.logs[name].open("w") as f:
            self.procs[name] = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
        return self.procs[name]

    def log(self, name: str) -> str:
        return self.logs[name].read_text()

    def at(self, t_s: float) -> int:
        """Sleep until t0 + t_s; the wall clock then (ns)."""
        assert self.t0_ns is not None, "check_started() first"
        return sleep_until_ns(self.t0_ns + int(t_s * 1e9))

    def check_started(self) -> None:
        """Wait until every station is running (its `t0 = …; running` line) and take t0 from them."""
        self.t0_ns = wait_running(self.procs, self.logs)

    def finish(self, expect_ok: tuple[str, ...] = ("slave", "master", "copilot")) -> dict:
        for name, p in self.procs.items():
            try:
                p.wait(timeout=self.duration_s + 30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            if name in expect_ok:
                assert p.returncode == 0, f"{name} exited with {p.returncode}:\n{self.log(name)}"
        self.router.close()
        return read_signals(self.out)

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait()
        self.router.close()


@pytest.fixture
def make_run(tmp_path):
    runs: list[Run] = []

    def make(*args, **kwargs) -> Run:
        runs.append(Run(tmp_path, *args, **kwargs))
        return runs[-1]

    yield make
    for r in runs:
        r.close()


# ---------------------------------------------------------------- reading the slave's signals


def first_at(t_ns: np.ndarray, ok: np.ndarray, after_ns: int) -> int:
    """The first time at or after `after_ns` where `ok` holds; fails when it never does."""
    idx = np.flatnonzero((t_ns >= after_ns) & ok)
    assert idx.size, "the expected state never occurred"
    return int(t_ns[idx[0]])


def ticks_late(t_a: np.ndarray, due_ns: int, event_ns: int) -> int:
    """How many slave ticks after the first one at or after `due_ns` the event's tick `event_ns` came (0: that
    very tick; negative: before it). Bounds in ticks, not in wall time: a busy machine may run the slave's
    ticks late, and what is checked is that the first tick that should react does."""
    return int(np.searchsorted(t_a, event_ns) - np.searchsorted(t_a, due_ns))


def sent_ns(slave, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(consumption time, send time) of every command recorded in the age signal `name`."""
    t, age = slave.get(name)
    return t, t - np.round(age[:, 0] * 1e9).astype(np.int64)


def last_before(t_ns: np.ndarray, before_ns: int) -> int:
    idx = np.flatnonzero(t_ns < before_ns)
    assert idx.size
    return int(t_ns[idx[-1]])


def target_steps_m(slave) -> tuple[np.ndarray, np.ndarray]:
    """Per-tick displacement of the safe target the slave sent (aligned with the authority ticks)."""
    t, x = slave.get("ee_target")
    return t[1:], np.linalg.norm(np.diff(x, axis=0), axis=1)


REACQUIRING_FAR_M = 0.01
"""A safe target at least this far from the final command has not caught up with it: the governor is still
re-acquiring (ordinary tracking keeps the target within ~4 mm of the command, and the PID asks for more than
the re-acquisition allowance at this distance)."""


def check_rate_limits(slave, min_reacquire_ticks: int = 0) -> tuple[float, float]:
    """No jump beyond the speed limit anywhere; every resumption after a hold starts at the re-acquisition
    rate, and while the target has not caught up with the command (≥ REACQUIRING_FAR_M from it, under the
    authority it resumed with) it keeps to the documented re-acquisition cap, min(max_ee_speed, ‖ẋ_sc‖ +
    reacquire_speed) (common.safety.MotionGovernor). `min_reacquire_ticks`: at least this many such ticks
    must have been checked. Returns (peak target speed, peak measured tool speed) in m/s."""
    t_a, auth = slave.get("authority")
    t_s, step_m = target_steps_m(slave)
    assert np.array_equal(t_a[1:], t_s), "authority and target ticks differ"
    assert step_m.max() <= LIMITS.max_ee_speed_m_s * DT_S + 1e-9, step_m.max() / DT_S
    code = auth[:, 0]
    started = np.flatnonzero(code < HOLD)[0]  # before the first command, holding is idle
    resumed = [k for k in range(started + 1, len(code)) if code[k] < HOLD and code[k - 1] >= HOLD]
    _, target = slave.get("ee_target")
    t_f, final = slave.get("final")
    assert np.array_equal(t_f, t_a), "final command and authority ticks differ"
    final = final.reshape(-1, 3, 3)  # per axis [x, ẋ, ẍ]
    far = np.linalg.norm(target - final[:, :, 0], axis=1) >= REACQUIRING_FAR_M
    cap_m = (
        np.minimum(
            LIMITS.max_ee_speed_m_s, np.linalg.norm(final[:, :, 1], axis=1) + LIMITS.reacquire_speed_m_s
        )
        * DT_S
    )
    reacquire_ticks = 0
    for k in resumed:
        assert step_m[k - 1] <= LIMITS.reacquire_speed_m_s * DT_S + 1e-9, (k, step_m[k - 1] / DT_S)
        j = k
        # The re-acquisition phase of this resumption: under the authority it resumed with (a later switch,
        # e.g. co-pilot-only → blend, moves the command but is no resumption) until it is near the command.
        while j < len(code) and code[j] == code[k] and far[j]:
            j += 1
        phase = np.arange(k, j)
        reacquire_ticks += phase.size
        if phase.size:
            # The cap follows the command's speed; the governor's bounded acceleration may keep a tick above a
            # falling cap, never above the phase's highest cap, and never rising while above it.
            speed, cap = step_m[phase - 1] / DT_S, cap_m[phase] / DT_S
            assert speed.max() <= cap.max() + 1e-7, (
                f"re-acquisition from tick {k}: peak {speed.max():.3f} m/s over {phase.size} ticks > the "
                f"highest cap {cap.max():.3f} m/s (min(v_max, command speed + reacquire_speed))"
            )
            rising = speed[1:] > np.maximum(cap[1:], speed[:-1]) + 1e-7
            assert not rising.any(), (
                f"re-acquisition from tick {k}: rose above the cap at tick {k + 1 + np.argmax(rising)}",
                speed.round(3),
                cap.round(3),
            )
    assert reacquire_ticks >= min_reacquire_ticks, (reacquire_ticks, min_reacquire_ticks)
    _, ee = slave.get("ee")  # per simulated tick: the physics advances dt per tick, whatever the wall clock
    ee_speed = np.linalg.norm(np.diff(ee, axis=0), axis=1) / DT_S
    return float(step_m.max() / DT_S), float(ee_speed.max())


def displacement_m(slave, name: str, t_from_ns: int, t_to_ns: int) -> float:
    """How far the signal's position moved away from where it was at `t_from_ns`, up to `t_to_ns`."""
    t, x = slave.get(name)
    sel = (t >= t_from_ns) & (t <= t_to_ns)
    assert sel.any()
    xs = x[sel]
    return float(np.linalg.norm(xs - xs[0], axis=1).max())


# ---------------------------------------------------------------- tests


def test_master_sigstop_fails_over_to_copilot_and_rejoins_then_copilot_sigkill(make_run):
    """Issue 5 test 2: a frozen master → co-pilot-only within watchdog + one tick; SIGCONT → blend again;
    a killed co-pilot → master-only within a tick of its liveliness loss."""
    run = make_run("faults-stop", duration_s=8.0)
    run.check_started()
    stop_ns = run.at(2.0)
    run.procs["master"].send_signal(signal.SIGSTOP)
    cont_ns = run.at(3.5)
    run.procs["master"].send_signal(signal.SIGCONT)
    kill_ns = run.at(5.5)
    run.procs["copilot"].send_signal(signal.SIGKILL)
    sig = run.finish(expect_ok=("slave", "master"))
    slave = sig["slave"]
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    assert (code[(t_a > run.t0_ns + 1.2e9) & (t_a < stop_ns)] == BLEND).all(), "not blending before the fault"

    t_m, _ = slave.get("forward_delay_s")
    last_master_ns = last_before(t_m, cont_ns)  # the last master command consumed before SIGCONT
    failover_ns = first_at(t_a, code == COPILOT_ONLY, stop_ns)
    failover_s = (failover_ns - last_master_ns) * 1e-9
    # the first tick past the watchdog timeout fails over (or the next: the timeout is a strict bound)
    # (the master process is alive, only stopped: its liveliness stays, so the watchdog alone fails over)
    assert 0 <= ticks_late(t_a, last_master_ns + WATCHDOG_NS, failover_ns) <= 1, failover_s
    assert failover_ns > last_master_ns, "failed over while master commands were still fresh"
    rejoin_ns = first_at(t_a, code == BLEND, cont_ns)
    rejoin_s = (rejoin_ns - cont_ns) * 1e-9
    assert rejoin_s <= 2.0, rejoin_s
    assert (code[(t_a >= failover_ns) & (t_a < rejoin_ns)] == COPILOT_ONLY).all()

    t_c, sent_c = sent_ns(slave, "copilot_delay_s")
    last_copilot_ns = last_before(t_c, kill_ns + int(1e9))
    assert sent_c[t_c == last_copilot_ns].max() <= kill_ns, "a co-pilot command sent after its SIGKILL"
    master_only_ns = first_at(t_a, code == MASTER_ONLY, kill_ns)
    master_only_s = (master_only_ns - last_copilot_ns) * 1e-9
    assert ticks_late(t_a, last_copilot_ns + WATCHDOG_NS, master_only_ns) <= 1, master_only_s
    assert (code[t_a >= master_only_ns] == MASTER_ONLY).all(), "the dead co-pilot came back"
    t_p, present = slave.get("copilot_present")
    gone_ns = first_at(t_p, present[:, 0] == 0.0, kill_ns)
    # Liveliness drives the fail-over, not the watchdog: master-only follows the loss within about a tick.
    master_only_after_gone_s = (master_only_ns - gone_ns) * 1e-9
    assert ticks_late(t_a, gone_ns, master_only_ns) <= 1, master_only_after_gone_s

    peak_target, peak_ee = check_rate_limits(slave)
    jump_m = displacement_m(slave, "ee", failover_ns - int(DT_S * 1e9), failover_ns + int(DT_S * 1e9))
    record_figure(
        "master SIGSTOP",
        "SIGSTOP master 1.5 s, then SIGCONT",
        "copilot_only, then blend",
        failover_after_last_command_s=failover_s,
        failover_after_sigstop_s=(failover_ns - stop_ns) * 1e-9,
        tool_step_at_failover_m=jump_m,
        rejoin_after_sigcont_s=rejoin_s,
        peak_target_speed_m_s=peak_target,
        peak_tool_speed_m_s=peak_ee,
    )
    record_figure(
        "co-pilot SIGKILL",
        "SIGKILL co-pilot",
        "master_only",
        master_only_after_last_command_s=master_only_s,
        master_only_after_kill_s=(master_only_ns - kill_ns) * 1e-9,
        liveliness_gone_after_kill_s=(gone_ns - kill_ns) * 1e-9,
        master_only_after_liveliness_gone_s=master_only_after_gone_s,
    )


def test_master_sigkill_holds_without_takeover_and_restarted_master_rejoins(make_run, tmp_path):
    """Issue 5 test 2 with `copilot_takeover = false`: a killed master → hold (decelerate, keep position)
    within a tick of its liveliness loss, the tool moving on at most at the path's speed until then;
    a restarted master (new boot epoch) → motion resumes at the re-acquisition rate, no jump."""
    run = make_run("faults-kill", duration_s=9.0, extra_toml="[safety]\ncopilot_takeover = false\n")
    run.check_started()
    kill_ns = run.at(2.0)
    run.procs["master"].send_signal(signal.SIGKILL)
    restart_ns = run.at(3.5)
    run.spawn("master", name="master2", out=tmp_path / "master2")
    sig = run.finish(expect_ok=("slave", "copilot", "master2"))
    slave = sig["slave"]
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    t_m, _ = slave.get("forward_delay_s")
    last_master_ns = last_before(t_m, restart_ns)
    hold_ns = first_at(t_a, code == HOLD, kill_ns)
    hold_s = (hold_ns - last_master_ns) * 1e-9  # negative: liveliness said "gone" before the watchdog
    assert ticks_late(t_a, last_master_ns + WATCHDOG_NS, hold_ns) <= 1, hold_s
    assert not (code == COPILOT_ONLY).any(), "the co-pilot took over although the scenario forbids it"

    t_p, present = slave.get("master_present")
    gone_ns = first_at(t_p, present[:, 0] == 0.0, kill_ns)
    # Liveliness, not the watchdog, holds: the delayed link still delivers the dead master's last 0.5 s of
    # commands, so without it the hold would come only a watchdog timeout after the last of them.
    hold_after_gone_s = (hold_ns - gone_ns) * 1e-9
    assert ticks_late(t_a, gone_ns, hold_ns) <= 1, hold_after_gone_s
    back_ns = first_at(t_p, present[:, 0] == 1.0, restart_ns)
    resume_ns = first_at(t_a, code < HOLD, back_ns)
    assert (code[(t_a >= hold_ns) & (t_a < resume_ns)] == HOLD).all()
    rejoin_s = (resume_ns - back_ns) * 1e-9
    assert rejoin_s <= 2.0, rejoin_s
    # Holding: the target decelerates to a standstill within v_max / a, then does not move at all.
    stop_after_ns = hold_ns + int((LIMITS.max_ee_speed_m_s / LIMITS.hold_decel_m_s2 + DT_S) * 1e9)
    decel_bound_m = LIMITS.max_ee_speed_m_s**2 / (2 * LIMITS.hold_decel_m_s2) + LIMITS.max_ee_speed_m_s * DT_S
    target_disp = displacement_m(slave, "ee_target", hold_ns, resume_ns - 1)
    assert target_disp <= decel_bound_m + 1e-9, target_disp
    assert displacement_m(slave, "ee_target", stop_after_ns, resume_ns - 1) < 1e-9
    ee_disp = displacement_m(slave, "ee", hold_ns, resume_ns - 1)
    ee_disp_since_kill = displacement_m(slave, "ee", kill_ns, resume_ns - 1)
    # The tool moves on at most at the path's speed until the hold, then stops within the deceleration.
    task = task_path(load_scenario(run.scenario))
    path_speed = np.linalg.norm(task.velocity_m_s(np.linspace(0.0, run.duration_s, 2001)), axis=1).max()
    until_hold_s = (hold_ns - kill_ns) * 1e-9  # as measured: the bound is on the motion, not on the time
    kill_bound_m = path_speed * until_hold_s + path_speed**2 / (2 * LIMITS.hold_decel_m_s2) + TRACKING_SLACK_M
    assert ee_disp_since_kill <= kill_bound_m, (ee_disp_since_kill, kill_bound_m)
    peak_target, peak_ee = check_rate_limits(slave, min_reacquire_ticks=50)
    record_figure(
        "master SIGKILL, no take-over",
        "SIGKILL master, restart 1.5 s later",
        "hold, then blend with the new epoch",
        hold_after_last_command_s=hold_s,
        hold_after_kill_s=(hold_ns - kill_ns) * 1e-9,
        liveliness_gone_after_kill_s=(gone_ns - kill_ns) * 1e-9,
        hold_after_liveliness_gone_s=hold_after_gone_s,
        tool_displacement_after_hold_m=ee_disp,
        tool_displacement_after_kill_m=ee_disp_since_kill,
        restart_to_alive_s=(back_ns - restart_ns) * 1e-9,
        rejoin_after_alive_s=rejoin_s,
        peak_target_speed_m_s=peak_target,
        peak_tool_speed_m_s=peak_ee,
    )


def test_estop_from_each_station_id_holds_until_reset(make_run):
    """Issue 5 test 5 (e-stop): an e-stop published from a client session under each station id → estop at
    the first tick after consumption; the target stands still until the explicit reset, then resumes. Then
    `teleop estop`'s stop and reset are each confirmed by the slave's own state."""
    from teleop.estop import Outcome, send_estop

    run = make_run("faults-estop", duration_s=8.0)
    with zenoh.open(client_config(run.ep)) as s:
        pub = s.declare_publisher(keys.estop(run.run_id))
        run.check_started()
        epoch, seq, events = time.time_ns(), 0, []
        for k, station in enumerate(("master", "copilot", "slave")):
            for engaged, at_s in ((True, 2.0 + 1.5 * k), (False, 2.9 + 1.5 * k)):
                run.at(at_s)
                seq += 1
                msg = EmergencyStop(station=station, epoch=epoch, seq=seq, send_ns=0, engaged=engaged)
                sent_ns = time.time_ns()
                pub.put(stamp_and_encode(msg, sent_ns))
                events.append((station, engaged, sent_ns))
        run.at(6.3)
        confirmations = [send_estop(run.ep, run.run_id, engaged=e) for e in (True, False)]
        sig = run.finish()
    assert confirmations == [(Outcome.CONFIRMED, "slave")] * 2
    slave = sig["slave"]
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    t_e, engaged = slave.get("estop_received")  # when the slave consumed each stop and reset
    stop_s, resume_s, still_m, ee_still_m = [], [], [], []
    for (station, _, on_ns), (_, _, off_ns) in zip(events[::2], events[1::2], strict=True):
        got_on_ns = first_at(t_e, engaged[:, 0] == 1.0, on_ns)
        got_off_ns = first_at(t_e, engaged[:, 0] == 0.0, off_ns)
        assert got_on_ns - on_ns <= DELIVERY_BOUND_S * 1e9, (station, (got_on_ns - on_ns) * 1e-9)
        estop_ns = first_at(t_a, code == ESTOP, on_ns)
        stop_s.append((estop_ns - on_ns) * 1e-9)
        # the stop holds from the first tick after it reached the slave (`estop_received` is its arrival
        # time), or the next when it arrived as the loop went from its hand-over to its step; the reset too
        assert ticks_late(t_a, got_on_ns, estop_ns) <= 1, (station, stop_s[-1])
        resume_ns = first_at(t_a, code == BLEND, off_ns)
        resume_s.append((resume_ns - off_ns) * 1e-9)
        assert got_off_ns - off_ns <= DELIVERY_BOUND_S * 1e9, (station, (got_off_ns - off_ns) * 1e-9)
        assert ticks_late(t_a, got_off_ns, resume_ns) <= 1, (station, resume_s[-1])
        assert (code[(t_a > on_ns) & (t_a < got_on_ns)] != ESTOP).all(), station
        assert (code[(t_a >= estop_ns) & (t_a < off_ns)] == ESTOP).all(), station
        standstill_ns = estop_ns + int((LIMITS.max_ee_speed_m_s / LIMITS.hold_decel_m_s2 + DT_S) * 1e9)
        still_m.append(displacement_m(slave, "ee_target", standstill_ns, off_ns))
        assert still_m[-1] < 1e-9, (station, still_m[-1])
        ee_still_m.append(displacement_m(slave, "ee", standstill_ns + int(0.1e9), off_ns))
    peak_target, peak_ee = check_rate_limits(slave)
    record_figure(
        "e-stop",
        "EmergencyStop from a client session as master, copilot, slave; reset 0.9 s later",
        "estop latched until reset, then blend",
        max_estop_after_publish_s=max(stop_s),
        max_resume_after_reset_s=max(resume_s),
        max_target_motion_while_stopped_m=max(still_m),
        max_tool_motion_while_stopped_m=max(ee_still_m),
        peak_target_speed_m_s=peak_target,
    )


def test_lossy_jittery_link_executes_in_order_and_holds_while_stale(make_run):
    """Issue 5 test 4 (loss and jitter): 10 % loss with 0.2 s retransmissions and 50 ms jitter on the
    master link, `stale_after_s = 0.65` → stale commands are never executed, the slave holds while nothing
    fresh arrives, and what it executes is in order with no duplicates."""
    stale_s, watchdog_ms = 0.65, 100.0
    run = make_run(
        "faults-link",
        duration_s=7.0,
        link="jitter_s = 0.05\nloss = 0.1",
        extra_toml=(
            f"[safety]\nstale_after_s = {stale_s}\nwatchdog_timeout_ms = {watchdog_ms}\n"
            "copilot_takeover = false\n"  # so a stalled master stream shows as a hold
        ),
    )
    run.check_started()
    sig = run.finish()
    slave = sig["slave"]
    t_m, age = slave.get("forward_delay_s")
    send_ns = t_m - np.round(age[:, 0] * 1e9).astype(np.int64)
    assert (np.diff(send_ns) > 0).all(), "master commands consumed out of order or twice"
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    t_d, used_age = slave.get("delayed_age_s")  # recorded on every tick a master command drives
    assert used_age.max() <= stale_s, used_age.max()
    _, sample_age = slave.get("forward_sample_age_s")  # what freshness judges: the age by sample time
    assert (sample_age[:, 0] >= age[:, 0]).all()
    age = sample_age
    fresh_ns = t_m[age[:, 0] <= stale_s]
    idx = np.searchsorted(fresh_ns, t_d, side="right") - 1
    assert (idx >= 0).all()
    since_fresh_s = (t_d - fresh_ns[idx]) * 1e-9
    assert since_fresh_s.max() <= watchdog_ms * 1e-3 + 1e-9, since_fresh_s.max()
    stale_count = slave.rejected.get("stale", 0)
    assert stale_count == int((age[:, 0] > stale_s).sum()) and stale_count > 0, slave.rejected
    running = t_a > t_a[np.flatnonzero(code < HOLD)[0]]
    hold_ticks = int((code[running] == HOLD).sum())
    assert hold_ticks > 0, "10 % loss with 0.2 s retransmissions never stalled the stream"
    peak_target, _ = check_rate_limits(slave)
    record_figure(
        "lossy link",
        "10% loss (tcp, 0.2 s retransmit), 50 ms jitter; stale_after 0.65 s, watchdog 100 ms",
        "stale rejected, hold while stale, in order, no duplicates",
        stale_rejected=stale_count,
        commands_consumed=len(t_m),
        hold_fraction=hold_ticks / int(running.sum()),
        max_executed_age_s=float(used_age.max()),
        peak_target_speed_m_s=peak_target,
    )


def test_slave_sigkill_stops_the_commanders_and_a_restarted_slave_resumes(make_run, tmp_path):
    """Issue 5 test 2 (slave): a slave killed while the pen presses on the surface → master and co-pilot
    see it gone by liveliness and stop streaming commands, and the master, rendering contact force up to
    the kill, renders zero force; a restarted slave is seen again, the commands resume, and the new slave
    reaches blend within the rate limits."""
    run = make_run("faults-slave", duration_s=10.0)
    # Kill in contact: 0.5 s before the task's deepest press after t = 2 s (the lift's lowest point), so the
    # estimator renders force at the kill and would go on rendering it through the gap.
    task = task_path(load_scenario(run.scenario))
    grid_s = np.linspace(2.0, 2.0 + task.lift_period_s, 1001)
    kill_s = float(grid_s[np.argmin(task.position_m(grid_s)[:, 2])]) - 0.5
    assert task.position_m(kill_s)[2] < SURFACE_TOP_Z_M, "the path is not in the surface at the kill"
    arrivals: list[tuple[int, str, bytes]] = []

    def on_sample(sample) -> None:
        arrivals.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    with zenoh.open(client_config(run.ep)) as s:
        subs = [
            s.declare_subscriber(k, on_sample)
            for k in (keys.master_commands(run.run_id), keys.copilot_commands(run.run_id))
        ]
        run.check_started()
        kill_ns = run.at(kill_s)
        run.procs["slave"].send_signal(signal.SIGKILL)
        restart_ns = run.at(kill_s + 0.5)
        run.spawn("slave", name="slave2", out=tmp_path / "slave2")
        sig = run.finish(expect_ok=("master", "copilot", "slave2"))
        for sub in subs:
            sub.undeclare()
    master = sig["master"]
    t_p, present = master.get("slave_present")
    gone_ns = first_at(t_p, present[:, 0] == 0.0, kill_ns)
    back_ns = first_at(t_p, present[:, 0] == 1.0, restart_ns)
    t_sent = np.array([decode(p).send_ns for _, _, p in arrivals], dtype=np.int64)
    is_master = np.array(["/master/" in k for _, k, _ in arrivals])
    # Each commander stops at its first tick that sees the slave gone (its own `slave_present`), and sends
    # nothing until it sees the slave again: judged by the send stamp, one tick of slack.
    streamed_total, resumed_s = 0, 0.0
    for name, mask in (("master", is_master), ("copilot", ~is_master)):
        t_q, q = sig[name].get("slave_present")
        gone_q, back_q = first_at(t_q, q[:, 0] == 0.0, kill_ns), first_at(t_q, q[:, 0] == 1.0, restart_ns)
        streamed = mask & (t_sent > gone_q + int(DT_S * 1e9)) & (t_sent < back_q)
        streamed_total += int(streamed.sum())
        assert streamed.sum() == 0, f"{name}: {streamed.sum()} commands sent while it saw the slave gone"
        # ... and resumes within a tick or two of seeing it again (its own loop ticks)
        after = t_sent[mask & (t_sent >= back_q)]
        grid, _ = sig[name].get("loop")
        assert after.size and ticks_late(grid, back_q, int(after[0])) <= 2, f"{name} did not resume"
        resumed_s = max(resumed_s, (after[0] - back_q) * 1e-9)
    t_f, force = master.get("force_rendered")
    before = (t_f > kill_ns - int(0.1e9)) & (t_f < kill_ns)  # the last 100 ms before the kill
    force_before_n = np.linalg.norm(force[before], axis=1)
    assert before.sum() >= 5 and (force_before_n > 1.0).all(), (
        f"force not rendered throughout the 100 ms before the kill ({force_before_n.round(3)} N): "
        "a zero while the slave is gone would show nothing"
    )
    gap = (t_f > gone_ns) & (t_f < back_ns)
    assert gap.sum() >= 10 and (force[gap] == 0.0).all(), (
        f"the master rendered up to {np.linalg.norm(force[gap], axis=1).max():.2f} N from a dead slave"
    )
    slave2 = read_signals(tmp_path / "slave2")["slave"]
    t_a, auth = slave2.get("authority")
    blend_ns = first_at(t_a, auth[:, 0] == BLEND, restart_ns)
    check_rate_limits(slave2)
    record_figure(
        "slave SIGKILL",
        "SIGKILL slave, restart 0.5 s later",
        "commanders stop, zero force; resume after restart",
        slave_gone_seen_after_kill_s=(gone_ns - kill_ns) * 1e-9,
        restart_to_alive_s=(back_ns - restart_ns) * 1e-9,
        commands_resumed_after_alive_s=resumed_s,
        restarted_slave_blend_after_alive_s=(blend_ns - back_ns) * 1e-9,
        commands_while_gone=int(streamed_total),
        kill_at_s=kill_s,
        min_force_last_100ms_before_kill_n=float(force_before_n.min()),
    )


class RouterProcess:
    """`python -m teleop.router --listen EP` (plain profile) as its own process, so a test can SIGKILL it."""

    def __init__(self, ep: str, log_path: Path):
        self.ep, self.log_path = ep, log_path
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> int:
        """Launch the router and wait until it accepts connections; the wall clock then (ns)."""
        env = os.environ | {"PYTHONUNBUFFERED": "1"}
        cmd = [sys.executable, "-m", "teleop.router", "--listen", self.ep]
        with self.log_path.open("a") as f:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
        wait_for_port(self.ep, timeout_s=10.0, alive=self.proc)
        assert self.proc.poll() is None, f"router exited:\n{self.log_path.read_text()}"
        return time.time_ns()

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class RouterProcessRun(Run):
    """A run whose router is a separate `teleop.router` process instead of a session in this process."""

    def open_router(self) -> RouterProcess:
        return RouterProcess(self.ep, self.tmp / "router.log")


def test_router_sigkill_and_restart_stations_reconnect_and_nothing_stale_executes(tmp_path):
    """Issue 5 test 3: SIGKILL the router mid-run, restart it on the same endpoint 0.5 s later → the
    stations keep running, the slave holds while no command arrives, every station is connected again
    within 2 s of the restart, and the slave is back in blend driven by fresh commands (every executed one at
    most stale_after_s old). Not a staleness test: the router drops, does not delay, what is published while
    it is down, so no stale command reaches the slave here (max executed age ≈ the 0.5 s link delay); stale
    rejection is tested with stale input by the link outage / delay step and lossy link tests."""
    run = RouterProcessRun(tmp_path, "faults-router", duration_s=6.0)
    try:
        run.check_started()
        kill_ns = run.at(2.0)
        run.router.kill()
        for name, p in run.procs.items():
            assert p.poll() is None, f"{name} exited when the router died:\n{run.log(name)}"
        respawn_ns = run.at(2.5)
        listening_ns = run.router.start()
        sig = run.finish()
    finally:
        run.close()
    slave, master = sig["slave"], sig["master"]
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    assert (code[(t_a > run.t0_ns + 1.2e9) & (t_a < kill_ns)] == BLEND).all(), "not blending before the fault"

    # (1) hold while no fresh command arrives (both commanders are cut off, so no fail-over is possible).
    t_m, _ = slave.get("forward_delay_s")
    last_master_ns = last_before(t_m, respawn_ns)
    hold_ns = first_at(t_a, code == HOLD, kill_ns)
    hold_s = (hold_ns - last_master_ns) * 1e-9
    assert ticks_late(t_a, last_master_ns + WATCHDOG_NS, hold_ns) <= 1, hold_s

    # (2) reconnect: every station sees the others alive again, commands flow, the slave blends.
    back_ns = []
    for station, role in ((slave, "master"), (slave, "copilot"), (master, "slave")):
        t_p, present = station.get(f"{role}_present")
        back_ns.append(first_at(t_p, present[:, 0] == 1.0, respawn_ns))
    reconnect_s = (max(back_ns) - respawn_ns) * 1e-9
    assert reconnect_s <= 2.0, reconnect_s
    blend_ns = first_at(t_a, code == BLEND, respawn_ns)
    blend_s = (blend_ns - respawn_ns) * 1e-9
    assert blend_s <= 2.0 + LIMITS.stale_after_s, blend_s  # reconnect, then one link delay of commands
    down = (t_a >= hold_ns) & (t_a < min(back_ns))
    assert (code[down] == HOLD).all(), "moved while the router was down"
    # Between reconnect and blend the co-pilot (LAN) may drive alone until the delayed master commands arrive.
    assert np.isin(code[(t_a >= hold_ns) & (t_a < blend_ns)], (HOLD, COPILOT_ONLY)).all()
    first_cmd_ns = first_at(t_m, t_m > 0, respawn_ns)
    assert (code[t_a >= blend_ns + int(0.5e9)] == BLEND).all(), "did not stay in blend after the restart"

    # (3) what drives is fresh: the age of the master command at each blend/master-only tick. (No stale input
    # exists in this fault, see the docstring; `stale_rejected` in the figures shows it.)
    t_d, used_age = slave.get("delayed_age_s")
    assert np.isin(t_d, t_a[(code == BLEND) | (code == MASTER_ONLY)]).all()
    assert used_age.max() <= LIMITS.stale_after_s, used_age.max()
    after = t_d >= respawn_ns
    assert after.any()
    peak_target, _ = check_rate_limits(slave)
    record_figure(
        "router SIGKILL",
        "SIGKILL router process, restart on the same endpoint 0.5 s later",
        "stations keep running, hold, reconnect, blend",
        hold_after_last_command_s=hold_s,
        hold_after_kill_s=(hold_ns - kill_ns) * 1e-9,
        router_listening_after_respawn_s=(listening_ns - respawn_ns) * 1e-9,
        reconnect_after_restart_s=reconnect_s,
        first_command_after_restart_s=(first_cmd_ns - respawn_ns) * 1e-9,
        blend_after_restart_s=blend_s,
        max_executed_age_s=float(used_age.max()),
        max_executed_age_after_restart_s=float(used_age[after].max()),
        stale_rejected=slave.rejected.get("stale", 0),
        peak_target_speed_m_s=peak_target,
    )


def test_link_outage_and_delay_step_hold_then_resume_in_order(make_run):
    """Issue 5 test 4 (outage, delay step): on the master → slave link a 2 s outage (tcp: held, released
    at its end), then a delay step 0.5 → 2.0 s and back to 0.5 s → what executes is in order with no
    duplicates and never older than stale_after_s; the slave holds during the outage and while the
    commands are stale, and resumes after each."""
    out_at_s, out_s, up_at_s, down_at_s, slow_s, stale_s = 1.5, 2.0, 4.5, 5.5, 2.0, 1.0
    run = make_run(
        "faults-outage",
        duration_s=9.0,
        extra_toml=f"[safety]\nstale_after_s = {stale_s}\ncopilot_takeover = false\n"
        + "".join(
            f'[[link.events]]\nat_s = {at_s}\nkind = "{kind}"\n{key} = {value}\ndirection = "forward"\n'
            for at_s, kind, key, value in (
                (out_at_s, "outage", "duration_s", out_s),
                (up_at_s, "delay", "delay_s", slow_s),
                (down_at_s, "delay", "delay_s", 0.5),
            )
        ),
    )
    run.check_started()
    sig = run.finish()
    slave = sig["slave"]
    ns = lambda t_s: run.t0_ns + int(t_s * 1e9)  # noqa: E731
    t_m, age = slave.get("forward_delay_s")  # every master command consumed, with its age
    send_ns = t_m - np.round(age[:, 0] * 1e9).astype(np.int64)
    assert (np.diff(send_ns) > 0).all(), "master commands consumed out of order or twice"
    # a tcp link: nothing is duplicated or overtaken
    rejected = slave.rejected
    assert rejected.get("duplicate_or_replay", 0) == rejected.get("out_of_order", 0) == 0, rejected
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    t_d, used_age = slave.get("delayed_age_s")
    assert used_age.max() <= stale_s, used_age.max()
    stale_count = slave.rejected.get("stale", 0)
    assert stale_count == int((age[:, 0] > stale_s).sum()) and stale_count > 0, slave.rejected

    # Outage: nothing consumed inside it; hold within watchdog + one tick; blend again soon after its end.
    out_end_ns = ns(out_at_s + out_s)
    assert not ((t_m >= ns(out_at_s)) & (t_m < out_end_ns)).any(), "delivered during the outage"
    last_before_out_ns = last_before(t_m, ns(out_at_s))
    hold1_ns = first_at(t_a, code == HOLD, last_before_out_ns)
    assert 0 <= ticks_late(t_a, last_before_out_ns + WATCHDOG_NS, hold1_ns) <= 1, (
        hold1_ns - last_before_out_ns
    ) * 1e-9
    assert (code[(t_a >= hold1_ns) & (t_a < out_end_ns)] == HOLD).all(), "moved during the outage"
    burst = t_m == t_m[t_m >= out_end_ns][0]  # released together, at the slave's first wake after the end
    assert burst.sum() > 100 and (age[burst, 0] > stale_s).any(), "the outage did not hold commands back"
    resume1_ns = first_at(t_a, code == BLEND, out_end_ns)
    fresh1_ns = int(t_m[(t_m >= out_end_ns) & (age[:, 0] <= stale_s)][0])  # the first fresh one after it
    assert ticks_late(t_a, fresh1_ns, resume1_ns) <= 1, (resume1_ns - fresh1_ns) * 1e-9

    # Delay step: the stream stalls for the extra delay, then arrives stale → hold until fresh ones arrive.
    last_fast_ns = last_before(t_m, ns(up_at_s + slow_s))  # the last 0.5 s-delay command
    hold2_ns = first_at(t_a, code == HOLD, last_fast_ns)
    assert 0 <= ticks_late(t_a, last_fast_ns + WATCHDOG_NS, hold2_ns) <= 1, (hold2_ns - last_fast_ns) * 1e-9
    slow = (t_m >= ns(up_at_s + slow_s - 0.1)) & (t_m < ns(down_at_s + slow_s - 0.1))
    assert slow.sum() > 50 and (age[slow, 0] > stale_s).all(), "the 2 s delay did not apply"
    fresh_again_ns = int(t_m[(t_m > last_fast_ns) & (age[:, 0] <= stale_s)][0])
    assert (code[(t_a >= hold2_ns) & (t_a < fresh_again_ns)] == HOLD).all(), "moved on stale commands"
    resume2_ns = first_at(t_a, code == BLEND, fresh_again_ns)
    assert ticks_late(t_a, fresh_again_ns, resume2_ns) <= 1, (resume2_ns - fresh_again_ns) * 1e-9
    assert (code[t_a >= resume2_ns + int(0.2e9)] == BLEND).all(), "did not stay in blend after the faults"
    peak_target, _ = check_rate_limits(slave)
    record_figure(
        "link outage + delay step",
        "forward link: 2 s outage at 1.5 s (tcp), delay 0.5 → 2.0 s at 4.5 s, → 0.5 s at 5.5 s; "
        "stale_after 1.0 s",
        "hold during outage and while stale, resume, in order, no duplicates",
        hold_after_last_command_s=(hold1_ns - last_before_out_ns) * 1e-9,
        resume_after_outage_end_s=(resume1_ns - out_end_ns) * 1e-9,
        commands_released_at_outage_end=int(burst.sum()),
        delay_step_hold_after_last_fast_command_s=(hold2_ns - last_fast_ns) * 1e-9,
        delay_step_hold_duration_s=(resume2_ns - hold2_ns) * 1e-9,
        resume_after_first_fresh_command_s=(resume2_ns - fresh_again_ns) * 1e-9,
        stale_rejected=stale_count,
        commands_consumed=len(t_m),
        max_executed_age_s=float(used_age.max()),
        peak_target_speed_m_s=peak_target,
    )


def test_replayed_master_commands_from_the_wire_are_never_executed(make_run):
    """Issue 5 test 5 (replay): a client session records 1 s of real master commands off the wire, then
    re-publishes them 2 s later on the master's key → the slave executes none (each counted as
    duplicate_or_replay or stale), keeps executing the live stream in order, and stays in blend."""
    run = make_run("faults-replay", duration_s=6.0)
    recorded: list[bytes] = []
    recording = [False]

    def on_sample(sample) -> None:
        if recording[0]:
            recorded.append(sample.payload.to_bytes())

    with zenoh.open(client_config(run.ep)) as s:
        sub = s.declare_subscriber(keys.master_commands(run.run_id), on_sample)
        pub = s.declare_publisher(keys.master_command(run.run_id))
        run.check_started()
        run.at(1.0)
        recording[0] = True
        run.at(2.0)
        recording[0] = False
        sub.undeclare()
        replay = list(recorded)
        replay_ns = run.at(4.0)
        for payload in replay:
            pub.put(payload)
        replay_end_ns = time.time_ns()
        sig = run.finish()
    n = len(replay)
    assert n >= 80, f"recorded only {n} master commands in 1 s"
    slave = sig["slave"]
    rejected = slave.rejected
    # duplicate_or_replay for a command the slave had accepted; out_of_order if it never had (none here:
    # the link is tcp, so every recorded command was accepted); stale if older than stale_after_s
    replay_rejected = sum(rejected.get(r, 0) for r in ("duplicate_or_replay", "out_of_order", "stale"))
    assert replay_rejected == n, (n, rejected)
    t_m, age = slave.get("forward_delay_s")
    send_ns = t_m - np.round(age[:, 0] * 1e9).astype(np.int64)
    assert (np.diff(send_ns) > 0).all(), "a master command executed twice or out of order"
    after = t_m >= replay_ns
    assert after.sum() > 100 and (age[after, 0] <= LIMITS.stale_after_s).all(), "an old command executed"
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    assert (code[(t_a > run.t0_ns + int(1.2e9))] == BLEND).all(), "the replay disturbed the slave"
    peak_target, _ = check_rate_limits(slave)
    record_figure(
        "replay",
        "1 s of recorded master commands re-published 2 s later from a client session",
        "none executed, counted as duplicate_or_replay/stale; blend throughout",
        replayed=n,
        rejected_duplicate_or_replay=rejected.get("duplicate_or_replay", 0),
        rejected_stale=rejected.get("stale", 0),
        replay_publish_s=(replay_end_ns - replay_ns) * 1e-9,
        peak_target_speed_m_s=peak_target,
    )


def test_copilot_sigstop_goes_master_only_and_rejoins(make_run):
    """Issue 5 test 2 (co-pilot SIGSTOP): a frozen co-pilot → master-only within watchdog + one tick of its
    last consumed command; SIGCONT → blend again within 2 s, with no jump beyond the rate limits."""
    run = make_run("faults-copilot-stop", duration_s=6.0)
    run.check_started()
    stop_ns = run.at(2.0)
    run.procs["copilot"].send_signal(signal.SIGSTOP)
    cont_ns = run.at(3.5)
    run.procs["copilot"].send_signal(signal.SIGCONT)
    sig = run.finish()
    slave = sig["slave"]
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    assert (code[(t_a > run.t0_ns + 1.2e9) & (t_a < stop_ns)] == BLEND).all(), "not blending before the fault"

    t_c, sent_c = sent_ns(slave, "copilot_delay_s")
    last_copilot_ns = last_before(t_c, cont_ns)  # the last co-pilot command consumed before SIGCONT
    assert sent_c[t_c == last_copilot_ns].max() <= stop_ns, "a co-pilot command sent while stopped"
    master_only_ns = first_at(t_a, code == MASTER_ONLY, stop_ns)
    master_only_s = (master_only_ns - last_copilot_ns) * 1e-9
    assert 0 <= ticks_late(t_a, last_copilot_ns + WATCHDOG_NS, master_only_ns) <= 1, master_only_s
    assert master_only_ns > last_copilot_ns, "master-only while co-pilot commands were still fresh"
    rejoin_ns = first_at(t_a, code == BLEND, cont_ns)
    rejoin_s = (rejoin_ns - cont_ns) * 1e-9
    assert rejoin_s <= 2.0, rejoin_s
    assert (code[(t_a >= master_only_ns) & (t_a < rejoin_ns)] == MASTER_ONLY).all()
    assert (code[t_a >= rejoin_ns + int(0.5e9)] == BLEND).all(), "did not stay in blend after SIGCONT"

    peak_target, peak_ee = check_rate_limits(slave)
    dt_ns = int(DT_S * 1e9)
    step_m = displacement_m(slave, "ee", master_only_ns - dt_ns, master_only_ns + dt_ns)
    record_figure(
        "co-pilot SIGSTOP",
        "SIGSTOP co-pilot 1.5 s, then SIGCONT",
        "master_only, then blend",
        master_only_after_last_command_s=master_only_s,
        master_only_after_sigstop_s=(master_only_ns - stop_ns) * 1e-9,
        tool_step_at_master_only_m=step_m,
        tool_travel_master_only_m=displacement_m(slave, "ee", stop_ns, rejoin_ns),
        tool_step_at_rejoin_m=displacement_m(slave, "ee", rejoin_ns - dt_ns, rejoin_ns + dt_ns),
        rejoin_after_sigcont_s=rejoin_s,
        peak_target_speed_m_s=peak_target,
        peak_tool_speed_m_s=peak_ee,
    )
