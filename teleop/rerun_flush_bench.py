"""What a Rerun flush costs the loop thread: in-process `RunLog` against worker mode, in one run.

`python -m teleop.rerun_flush_bench [--flushes N] [--rate HZ]`. Each mode runs in a fresh process (so its
RSS says what it imported) and logs like the slave at each logging tick: ~30 scalars, 5 positions, 7 joint
values and the end effector's path strip; it times every `set_time_ns` (the call that triggers a flush every
`flush_ticks` = 200 ticks) and the whole tick's logging. Ticks are paced at `--rate` (default 400/s, four
times the slave's 100 logging ticks/s, to keep the run short; a batch holds the same 200 ticks either way).

In worker mode a batch bigger than the pipe (64 kB) is written over several ticks: the sending tick writes
what the pipe takes and the next ticks' `set_time_ns` the rest, as the worker reads. `batch_total` is the
loop thread's whole time for one batch: the sending tick's `set_time_ns` plus those of the ticks that found
bytes of it still waiting (`retry_ticks` of them). Automatic GC is off and everything allocated before is
frozen during the measured loop, as in `common.runtime`'s loop.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MODES = ("in_process", "worker", "worker_1mb_pipe", "worker_nice_0")
# slave_station.robot's model, named here so as not to import PyBullet into the measured process's RSS
URDF = Path(__file__).resolve().parents[1] / "slave_station" / "urdf" / "iiwa14_r820.urdf"
JOINTS = tuple(f"iiwa_joint_{k}" for k in range(1, 8))


def _rss_mb(pid: int | str = "self") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e6
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def run_mode(mode: str, flushes: int, rate_hz: float, out: Path) -> dict:
    """Log `flushes` x 200 ticks in this process in `mode`; timings and memory."""
    import common.rerun_log as rl

    if mode == "worker_nice_0":
        rl.WORKER_NICE = 0
    if mode == "worker_1mb_pipe":
        rl.WORKER_PIPE_BYTES = 1 << 20  # Linux's cap for an unprivileged user (/proc/sys/fs/pipe-max-size)
    viz = rl.RunLog("bench", "slave", out, worker=mode != "in_process")
    viz.log_robot_urdf(URDF, JOINTS)
    t0 = 1_800_000_000_000_000_000
    viz.set_t0_ns(t0)
    flush_dt, other_dt, tick_dt = [], [], []
    batch_total: list[float] = []  # per batch: its sending tick's set_time_ns + the retries that fed it
    retries: list[int] = []
    back = viz._back
    period = 1.0 / rate_hz
    # As the station's loop does (common.runtime): no collection may land in a measured tick.
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        next_wake = time.perf_counter()
        for i in range(flushes * 200):
            a = 0.02 * i
            # 2 mm a tick: the path grows
            p = (0.5 + 0.1 * np.cos(a), 0.1 * np.sin(a), 0.4 + 0.01 * np.sin(3 * a))
            owed = back is not None and back.backlog  # this call feeds the pipe with the last batch's rest
            start = time.perf_counter()
            viz.set_time_ns(t0 + i * 10_000_000)
            mid = time.perf_counter()
            sent = viz._pending == 0 and i > 0  # set_time_ns just sent the buffers
            if sent:
                batch_total.append(mid - start)
                retries.append(0)
            elif owed and batch_total:
                batch_total[-1] += mid - start
                retries[-1] += 1
            for name in ("target", "delayed", "restored", "copilot", "final"):
                viz.log_position(name, p)
            viz.log_vector("weights/copilot", (0.5, 0.5, 0.5), ("x", "y", "z"))
            viz.log_vector("force/measured", (0.1, 0.2, 9.8), ("x", "y", "z"))
            viz.log_scalar("loop/slave/step_us", 500.0)
            viz.log_scalar("loop/slave/start_lateness_us", 20.0)
            viz.log_joint_positions([0.01 * a] * 7)
            viz.log_position("ee", p)
            viz.log_path_point("ee", p)
            end = time.perf_counter()
            (flush_dt if sent else other_dt).append(mid - start)
            tick_dt.append(end - start)
            next_wake += period
            time.sleep(max(0.0, next_wake - time.perf_counter()))
    finally:
        gc.enable()
        gc.unfreeze()
    res = {
        "mode": mode,
        "first_flush_us": flush_dt[0] * 1e6,  # warm-up (first use of Rerun's code paths), kept apart
        "flush_set_time_ns": _pct(flush_dt[1:]) | {"n": len(flush_dt) - 1},
        "batch_total": _pct(batch_total[1:]) | {"retry_ticks_max": max(retries[1:], default=0)},
        "other_set_time_ns": _pct(other_dt),
        "tick_logging": _pct(tick_dt),
        "station_rss_mb": _rss_mb(),
        "rerun_imported": "rerun" in sys.modules,
        "pyarrow_imported": "pyarrow" in sys.modules,
    }
    if viz._worker is not None:
        res["worker_rss_mb"] = _rss_mb(viz._worker.pid)
        res["worker_peak_rss_mb"] = viz.worker_peak_rss_mb()
    t = time.perf_counter()
    viz.close()
    res["close_s"] = time.perf_counter() - t
    res["dropped_batches"] = viz.dropped_batches
    res["file_mb"] = out.stat().st_size / 1e6
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flushes", type=int, default=16)
    p.add_argument("--rate", type=float, default=400.0, help="logging ticks per second")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES[:3]), help="modes to compare")
    p.add_argument("--mode", choices=MODES, help="run one mode here (internal)")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.mode:
        print(json.dumps(run_mode(args.mode, args.flushes, args.rate, args.out)))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes:
            cmd = [sys.executable, "-m", "teleop.rerun_flush_bench", "--mode", mode]
            cmd += ["--flushes", str(args.flushes), "--rate", str(args.rate), "--out", f"{tmp}/{mode}.rrd"]
            res = subprocess.run(cmd, capture_output=True, text=True, check=True, env=os.environ)
            print(res.stdout.strip())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
