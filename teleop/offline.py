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


TICK_SIGNAL = {"master": "master_fused", "copilot": "copilot_filtered", "slave": "final"}
"""A signal each station records at every one of its ticks (at the tick's time)."""


def _live_replay(s: Scenario, live_recording: str | Path | None):
    """(t0, each station's recorded tick times, its recorded signals) of a live run to replay, or None for
    a scenario without live pilots."""
    from common.signals import read_signals

    if not any(m.live for m in (*s.masters, s.copilot)):
        return None
    if live_recording is None:
        raise LiveRecordingError(
            f"scenario {s.name!r} has live pilots: run it with `teleop up`, or replay a live run's folder "
            "with `teleop experiment RUN_DIR`"
        )
    recorded = read_signals(live_recording)
    ticks = {role: [int(t) for t in sig.get(TICK_SIGNAL[role])[0].tolist()] for role, sig in recorded.items()}
    return int(recorded["master"].meta["t0_ns"]), ticks, recorded


def run_offline(
    s: Scenario,
    out_dir: str | Path,
    *,
    run_id: str = "offline",
    rerun: bool = True,
    live_recording: str | Path | None = None,
) -> dict:
    """Run the scenario offline into `out_dir` (signals, recordings); return timing facts.

    A scenario with live pilots replays the run in `live_recording` (its folder): each station steps at its
    own recorded tick times from that run's t0, and each live pilot gets the sample its tick consumed,
    through the same mapping, so X_mc (and a live co-pilot's X_cpf) are that run's bit for bit."""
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
    # Which stations step at each instant: all of them on one grid, or, replaying a live run, each at the
    # times it stepped then (each station's own loop), so every live pilot's sample meets its own tick.
    schedule = [(t0 + k * period_ns, roles) for k in range(n_ticks)]
    feeds = {}
    if replay is not None:
        from teleoperators.console.driver import RecordedFeed
        from teleoperators.live import LiveOperator

        _, recorded_ticks, recorded = replay
        events = sorted((t, roles.index(r), r) for r in roles for t in recorded_ticks[r])
        schedule = [(t, [r]) for t, _, r in events]
        n_ticks = len(recorded_ticks["master"])
        for role in roles:
            pilots = [op for op in getattr(stations[role], "operators", []) if isinstance(op, LiveOperator)]
            if pilots:
                rows = {op.name: recorded[role].get(f"{op.name}_sample") for op in pilots}
                feeds[role] = RecordedFeed(pilots, rows)
    steps = {role: 0 for role in roles}
    wall0 = time.perf_counter()
    for t, stepping in schedule:
        for role in stepping:  # deliver what the links released before this tick, at its release time
            for _, inbox in inboxes[role]:
                for release_ns, msg in inbox.pop_ready_timed(t - 1):
                    stations[role].receive(msg, release_ns)
        for role in stepping:
            c0, cpu0 = time.perf_counter_ns(), time.thread_time_ns()
            if role in feeds:
                feeds[role].before_step(t)
            stations[role].step(t, publisher(role, t))
            steps[role] += 1
            step_ns = time.perf_counter_ns() - c0
            signals[role].record("loop", t, (0, step_ns, 0, time.thread_time_ns() - cpu0))
            if viz[role].due(t, "loop"):
                viz[role].set_time_ns(t)
                viz[role].log_scalar(f"loop/{role}/step_us", step_ns * 1e-3)
    wall_s = time.perf_counter() - wall0
    stations["slave"].robot.close()
    for role in roles:
        signals[role].meta["loop"] = {
            "ticks": steps[role],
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
