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


def run_offline(s: Scenario, out_dir: str | Path, *, run_id: str = "offline", rerun: bool = True) -> dict:
    """Run the scenario offline into `out_dir` (signals, recordings); return timing facts."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = OFFLINE_T0_NS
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
    wall0 = time.perf_counter()
    for k in range(n_ticks):
        t = t0 + k * period_ns
        for role in roles:  # deliver what the links released before this tick, at its release time
            for _, inbox in inboxes[role]:
                for release_ns, msg in inbox.pop_ready_timed(t - 1):
                    stations[role].receive(msg, release_ns)
        for role in roles:
            c0, cpu0 = time.perf_counter_ns(), time.thread_time_ns()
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
