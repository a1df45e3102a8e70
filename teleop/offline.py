"""Offline run: every station's step code in one process, on simulated time, the link as a queue.

Deterministic for a seed and much faster than real time. It uses the same stations, inboxes (decoding,
validation, link emulation) and signal recording as a distributed run; only the clock and the transport
differ. Ordering within a tick mirrors the distributed loop: messages the links release before a tick are
consumed before that tick's steps; anything published at a tick is seen at the next tick at the earliest.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import msgspec

from common import keys
from common.assembly import (
    copilot_deadmen,
    copilot_operators,
    master_deadmen,
    master_operators,
    station_inputs,
    station_outputs,
)
from common.inbox import stamp_and_encode
from common.rerun_log import RunLog
from common.scenario import Scenario
from common.signals import SignalLog, write_signals
from common.station_main import run_meta
from copilot_station.config import CopilotConfig
from copilot_station.station import CopilotStation
from master_station.config import MasterConfig
from master_station.station import MasterStation
from slave_station.build import build_slave

log = logging.getLogger(__name__)

OFFLINE_T0_NS = 1_800_000_000_000_000_000
"""A fixed task-clock origin, so offline runs are bit-for-bit repeatable."""


class LiveRecordingError(ValueError):
    """A scenario with live pilots needs their recording to run offline."""


def _live_replay(s: Scenario, live_recording: str | Path | None):
    """(t0, tick times, the master's recorded signals) of a live run to replay, or None for a scenario
    without live pilots."""
    from common.signals import read_signals

    live = [m for m in (*s.masters, s.copilot) if m.live]
    if not live:
        return None
    if live_recording is None:
        raise LiveRecordingError(
            f"scenario {s.name!r} has live pilots: run it with `teleop up`, or replay a live run's folder "
            "with `teleop experiment RUN_DIR`"
        )
    if s.copilot.enabled and s.copilot.live:
        raise LiveRecordingError("replaying a live co-pilot is not supported yet; only live masters")
    master = read_signals(live_recording)["master"]
    t_ns, _ = master.get("master_fused")
    return int(master.meta["t0_ns"]), [int(t) for t in t_ns.tolist()], master


def run_offline(
    s: Scenario,
    out_dir: str | Path,
    *,
    run_id: str = "offline",
    rerun: bool = True,
    live_recording: str | Path | None = None,
) -> dict:
    """Run the scenario offline into `out_dir` (signals, recordings); return timing facts.

    A scenario with live pilots replays the run in `live_recording` (its folder): every station steps at the
    master's recorded tick times from its t0, and each live pilot gets the sample its tick consumed, through
    the same mapping, so X_mc is that run's bit for bit."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    replay = _live_replay(s, live_recording)
    t0 = OFFLINE_T0_NS if replay is None else replay[0]
    roles = ["master", "copilot", "slave"] if s.copilot.enabled else ["master", "slave"]
    signals = {}
    viz = {}
    for role in roles:
        signals[role] = SignalLog(role, meta=run_meta(s, role, run_id, "offline") | {"epoch": 1, "t0_ns": t0})
        viz[role] = RunLog(run_id, role, out / "rerun" / f"{role}.rrd" if rerun else None)
        viz[role].set_t0_ns(t0)
    stations = {
        "master": MasterStation(
            MasterConfig.from_scenario(s),
            master_operators(s),
            t0_ns=t0,
            epoch=1,
            signals=signals["master"],
            viz=viz["master"],
            deadmen=master_deadmen(s),
        ),
        "slave": build_slave(s, epoch=1, signals=signals["slave"], viz=viz["slave"]),
    }
    stations["slave"].t0_ns = t0
    if s.copilot.enabled:
        stations["copilot"] = CopilotStation(
            CopilotConfig.from_scenario(s),
            copilot_operators(s),
            t0_ns=t0,
            epoch=1,
            signals=signals["copilot"],
            viz=viz["copilot"],
            deadmen=copilot_deadmen(s),
        )
    inboxes = {role: station_inputs(role, s, run_id, signals[role]) for role in roles}
    for subs in inboxes.values():
        for _, inbox in subs:
            inbox.set_t0_ns(t0)
    routes = {role: station_outputs(role, run_id) for role in roles}

    def publisher(role: str, now_ns: int):
        def publish(channel: str, msg) -> None:
            key = routes[role][channel]
            payload = stamp_and_encode(msg, now_ns)
            for subs in inboxes.values():
                for pattern, inbox in subs:
                    if keys.matches(pattern, key):
                        inbox.push_payload(payload, now_ns)

        return publish

    period_ns = int(round(s.control_dt_s * 1e9))
    n_ticks = int(round(s.duration_s / s.control_dt_s))
    ticks = [t0 + k * period_ns for k in range(n_ticks)]
    feeds = {}
    if replay is not None:
        from teleoperators.console.driver import RecordedFeed
        from teleoperators.live import LiveOperator

        ticks, recorded = replay[1], replay[2]
        n_ticks = len(ticks)
        pilots = [op for op in stations["master"].operators if isinstance(op, LiveOperator)]
        feeds["master"] = RecordedFeed(pilots, {op.name: recorded.get(f"{op.name}_sample") for op in pilots})
    wall0 = time.perf_counter()
    for t in ticks:
        for role in roles:  # deliver what the links released before this tick, at its release time
            for _, inbox in inboxes[role]:
                for release_ns, msg in inbox.pop_ready_timed(t - 1):
                    stations[role].receive(msg, release_ns)
        for role in roles:
            c0, cpu0 = time.perf_counter_ns(), time.thread_time_ns()
            if role in feeds:
                feeds[role].before_step(t)
            stations[role].step(t, publisher(role, t))
            step_ns = time.perf_counter_ns() - c0
            signals[role].record("loop", t, (0, step_ns, 0, time.thread_time_ns() - cpu0))
            if viz[role].due(t, "loop"):
                viz[role].set_time_ns(t)
                viz[role].log_scalar(f"loop/{role}/step_us", step_ns * 1e-3)
    wall_s = time.perf_counter() - wall0
    stations["slave"].robot.close()
    for role in roles:
        signals[role].meta["loop"] = {
            "ticks": n_ticks,
            "overruns": 0,
            "missed_ticks": 0,
            "period_ns": period_ns,
        }
        write_signals(signals[role], out)
        viz[role].close()
    facts = {"wall_s": wall_s, "simulated_s": n_ticks * s.control_dt_s, "ticks": n_ticks}
    facts["realtime_factor"] = facts["simulated_s"] / wall_s if wall_s > 0 else None
    (out / "offline.json").write_bytes(msgspec.json.encode(facts))
    log.info(
        "offline: %.1f s simulated in %.2f s (%.0fx real time)",
        facts["simulated_s"],
        wall_s,
        facts["realtime_factor"] or 0,
    )
    return facts
