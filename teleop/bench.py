"""`teleop bench --out DIR`: speed and memory, each figure next to a baseline measured in the same run.

Every figure is a median and p99 over repeated, interleaved runs on this machine. It writes
`DIR/bench.json` and regenerates `docs/benchmarks.md` (tables and two plots). Sections:

- parts: each piece of a station tick timed alone (operator, KF fusion numpy vs filterpy, encoding,
  decoding, IK + physics at 100 Hz and 1 kHz, signal recording, Rerun logging);
- transport: one-way latency through our input path (Zenoh → inbox → link with zero delay → station)
  against raw zenoh-python pub/sub between the same two processes and router, interleaved in 0.5 s blocks,
  at 100 Hz and 1 kHz; and the error of the measured delay against 0.5 s injected, at 100 Hz (the
  contract's figure) and 1 kHz, split into the transport to the receiver and the link's release lateness;
- loops: a full `teleop up` at 100 Hz and at 1 kHz (per-station step µs, jitter, overruns, longest run
  of consecutive overruns), beside a bare loop (same sleep-then-spin, no work) running at the same time;
- offline: `teleop experiment` speed as a multiple of real time;
- scaling: 2/4/8 masters with 1/2/4 co-pilots at 1 kHz;
- memory: peak RSS of each station and of `teleop up` as a whole; Rerun file size per minute.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np

from common.provenance import REPO_ROOT, git_sha, package_versions
from common.scenario import SURFACE_TOP_Z_M, load_scenario
from common.zenoh_net import free_tcp_endpoint

log = logging.getLogger(__name__)

SCENARIO = REPO_ROOT / "scenarios" / "triple_pilot.toml"
DOC = REPO_ROOT / "docs" / "benchmarks.md"


def pct(x, unit_scale: float = 1.0) -> dict:
    """{"p50", "p99", "n"} of a sample (scaled), None-safe."""
    a = np.asarray(x, dtype=np.float64) * unit_scale
    if a.size == 0:
        return {"p50": None, "p99": None, "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


def _time_calls(fn, n: int, repeats: int = 5) -> dict:
    """µs per call: every call timed, over `repeats` interleaved batches."""
    samples = []
    for _ in range(repeats):
        for _ in range(n):
            t = time.perf_counter_ns()
            fn()
            samples.append(time.perf_counter_ns() - t)
    return pct(samples, 1e-3)


# ---------------------------------------------------------------- parts


def prime_restoration(restoration, states, period_s: float) -> None:
    """Show a restoration master commands carrying `states` (each (3, 3)), one per `period_s`, as the slave
    would: strategies that keep a history then have a full one (for timing them)."""
    from common.messages import MasterCommand

    for k, X in enumerate(states):
        ns = 10**18 + int(round(k * period_s * 1e9))
        restoration.observe(
            MasterCommand(
                station="master",
                epoch=1,
                seq=k,
                send_ns=ns,
                sample_ns=ns,
                state_m=np.asarray(X).tolist(),
                n_operators=1,
            )
        )


def bench_parts(n: int = 400) -> dict:
    from common.assembly import master_operators
    from common.control import ArbitrationInput
    from common.kalman import FusionKalman, make_preset
    from common.messages import MasterCommand, SlaveState, decode, encode
    from common.rerun_log import RunLog
    from common.signals import SignalLog
    from master_station.config import MasterConfig
    from master_station.station import MasterStation
    from slave_station.config import SlaveConfig, make_arbitration, make_restoration
    from slave_station.robot import IiwaSim, RobotConfig

    s = load_scenario(SCENARIO)
    op = master_operators(s)[0]
    t = [0.0]

    def operator():
        t[0] += 0.001
        op.position_m(t[0])

    out: dict[str, dict] = {"operator_position": _time_calls(operator, n)}
    z = np.full((2, 3), 0.3)
    for backend in ("numpy", "filterpy"):
        kf = FusionKalman(make_preset("paper", 0.001), 2, 0.001, backend=backend)
        out[f"kf_fusion_2x3_{backend}"] = _time_calls(lambda kf=kf: kf.step(z), n)
    t_ns = time.time_ns()  # real timestamps: the payload is as large as the master's
    msg = MasterCommand(
        station="master", epoch=1, seq=0, send_ns=t_ns, state_m=[[0.1] * 3] * 3, n_operators=2, sample_ns=t_ns
    )
    payload = encode(msg)
    out["encode_master_command"] = _time_calls(lambda: encode(msg), n)
    out["decode_master_command"] = _time_calls(lambda: decode(payload, MasterCommand), n)
    sig = SignalLog("bench")
    X = np.zeros((3, 3))
    out["signal_record"] = _time_calls(lambda: sig.record("x", 1, X), n)
    for rate in (100, 1000):
        cfg = SlaveConfig(control_dt_s=1.0 / rate)  # the station's physics substeps and IK rate
        robot = IiwaSim(
            RobotConfig(
                control_dt_s=cfg.control_dt_s,
                substeps=cfg.physics_substeps,
                ik_every_ticks=cfg.ik_every_ticks,
            )
        )
        robot.reset()
        home = robot.home_tool_pos_m()
        k = [0]

        def target(k=k, rate=rate, home=home):
            k[0] += 1
            return home + np.array([0.05 * np.sin(k[0] / rate), 0.05 * np.cos(k[0] / rate) - 0.05, 0.0])

        def ik_and_physics(robot=robot, target=target):
            robot.command(target())
            robot.step()

        out[f"ik_physics_{rate}hz"] = _time_calls(ik_and_physics, n // 2)
        out[f"physics_step_{rate}hz"] = _time_calls(robot.step, n // 2)  # substeps + sensors, no IK
        if rate == 1000:  # the same with the pen 3 mm into the soft silicon: Bullet solves the contact
            target_m = home.copy()
            for z_m in np.linspace(home[2], SURFACE_TOP_Z_M - 0.003, 400):
                target_m[2] = z_m
                robot.command(target_m)
                robot.step()
            out["physics_step_1000hz_in_contact"] = _time_calls(robot.step, n // 2)
        robot.close()
    with IiwaSim(RobotConfig()) as robot:
        q0 = robot.state().joint_pos_rad
        home = robot.home_tool_pos_m()
        out["ik_full_solve"] = _time_calls(lambda: robot._solve_ik(home + 0.01, q0), n // 2)
    cfg = SlaveConfig.from_scenario(s)  # the strategies the benchmarked scenario runs
    arbitration = make_arbitration(cfg)
    X = np.array([[0.55, 0.01, 0.0], [0.0, 0.06, -0.03], [0.2, 0.0, 0.0]])
    inp = ArbitrationInput(X, X + 0.001, X[:, 0] + 0.002, 0.001)
    for mode in dict.fromkeys((cfg.restoration, "ddpg_age")):  # the scenario's, and the station default
        restoration = make_restoration(SlaveConfig(restoration=mode))
        prime_restoration(restoration, [X] * 1200, 0.001)  # 1.2 s of commands at 1 kHz
        out[f"restoration_{mode}"] = _time_calls(lambda r=restoration: r.restore(X, 0.5), n)
    out[f"arbitration_{cfg.arbitration}"] = _time_calls(lambda: arbitration.weights(inp), n)
    # The master's delay-free force: its KF over the predicted slave state, the features, the estimator.
    master = MasterStation(MasterConfig.from_scenario(s), master_operators(s), t0_ns=0, epoch=1, signals=sig)
    state = SlaveState(
        station="slave",
        epoch=1,
        seq=0,
        send_ns=1,
        ee_pos_m=[0.55, 0.0, 0.199],
        ee_vel_m_s=[0.0] * 3,
        force_n=[0.0, 0.0, 1.0],
        joint_pos_rad=[0.0] * 7,
    )
    master.step(1, lambda ch, m: None)
    master.receive(state, 2)
    x_mc = np.array([0.55, 0.0, 0.199])
    out["force_estimate_master"] = _time_calls(lambda: master._estimated_force(x_mc), n)
    out["thread_handoff"] = bench_thread_handoff()
    with tempfile.TemporaryDirectory() as tmp:
        viz = RunLog("bench", "bench", Path(tmp) / "b.rrd")
        tick = [1_000_000_000]

        def log_tick():
            tick[0] += 1_000_000
            viz.set_time_ns(tick[0])
            for name in ("a", "b", "c", "d"):
                viz.log_position(name, (0.1, 0.2, 0.3))
            viz.log_vector("force/measured", (0.0, 0.0, 1.0), ("x", "y", "z"))

        out["rerun_log_tick_4pos_1vec"] = _time_calls(log_tick, n)
        viz.close()
    return out


def bench_thread_handoff(n: int = 2000, period_s: float = 1e-3) -> dict:
    """µs from a producer thread's `put` to a consumer thread blocked in `SimpleQueue.get(timeout)` waking
    with it: the hand-off our input path adds to the raw Zenoh callback (callback thread → loop thread)."""
    import queue
    import threading

    q: queue.SimpleQueue[int] = queue.SimpleQueue()
    lat: list[int] = []

    def consume() -> None:
        for _ in range(n):
            sent = q.get(timeout=5.0)
            lat.append(time.perf_counter_ns() - sent)

    t = threading.Thread(target=consume)
    t.start()
    for _ in range(n):
        time.sleep(period_s)  # the consumer is blocked, as the loop is between ticks
        q.put(time.perf_counter_ns())
    t.join()
    return pct(lat, 1e-3)


# ---------------------------------------------------------------- transport


def _peer(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "teleop.bench_peer", *args],
        cwd=REPO_ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


class Router:
    """A Python Zenoh router on a free port for one benchmark section."""

    def __enter__(self) -> str:
        from common.zenoh_net import wait_for_port

        self.ep = free_tcp_endpoint()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "teleop.router", "--listen", self.ep],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wait_for_port(self.ep)
        return self.ep

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


def bench_transport(rate_hz: float, duration_s: float, delay_s: float = 0.0) -> dict:
    """Interleaved raw vs ours one-way latency between two processes through one router."""
    with Router() as ep, tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "recv.json"
        recv = _peer(
            "recv",
            "--router",
            ep,
            "--control-rate",
            str(rate_hz),
            "--duration",
            str(duration_s + 2.0),
            "--delay",
            str(delay_s),
            "--out",
            str(out),
        )
        time.sleep(1.0)
        pub = _peer("pub", "--router", ep, "--rate", str(rate_hz), "--duration", str(duration_s))
        pub.wait(timeout=duration_s + 30)
        recv.wait(timeout=duration_s + 30)
        if recv.returncode != 0:
            raise RuntimeError(f"bench receiver failed: {recv.stderr.read()}")
        d = json.loads(out.read_text())
    raw = np.asarray(d["raw_ns"], dtype=np.float64) * 1e-3
    ours = (np.asarray(d["ours_ns"], dtype=np.float64) - delay_s * 1e9) * 1e-3
    r = {"raw_us": pct(raw), "ours_us": pct(ours)}
    arrivals = d.get("ours_arrival_ns", [])
    if arrivals and len(arrivals) == len(ours) and None not in arrivals:  # each reception with its arrival
        arrival = np.asarray(arrivals, dtype=np.int64)
        receive = np.asarray(d["ours_receive_ns"], dtype=np.int64)
        send = receive - np.asarray(d["ours_ns"], dtype=np.int64)
        # ours = transport to the callback (machine and Zenoh) + the link's release after its delay (ours)
        r["ours_transport_us"] = pct((arrival - send) * 1e-3)
        late_us = (receive - arrival - int(round(delay_s * 1e9))) * 1e-3
        if late_us.min() < 0.0:  # an invariant of the link, checked on every bench run
            raise RuntimeError(f"the link released a message {-late_us.min():.1f} µs before arrival + delay")
        r["ours_release_late_us"] = pct(late_us) | {"min": float(late_us.min())}
    if raw.size and ours.size:
        r["ratio_p50"] = r["ours_us"]["p50"] / r["raw_us"]["p50"]
        r["added_us_p99"] = r["ours_us"]["p99"] - r["raw_us"]["p99"]
    r["raw_samples_us"] = raw.tolist()
    r["ours_samples_us"] = ours.tolist()
    return r


# ---------------------------------------------------------------- full runs


def _scenario_file(tmp: Path, rate_hz: float, n_masters: int = 2, n_copilots: int = 1) -> Path:
    """The triple-pilot scenario at another rate / with more pilots."""
    import tomllib

    data = tomllib.loads(SCENARIO.read_text())
    data["control_rate_hz"] = rate_hz
    data["name"] = f"bench_{int(rate_hz)}hz_{n_masters}m{n_copilots}c"
    base = data["masters"]
    data["masters"] = [dict(base[k % len(base)], seed=100 + k) for k in range(n_masters)]
    data["copilot"]["n_operators"] = n_copilots
    path = tmp / f"{data['name']}.toml"
    path.write_text(_toml(data))
    return path


def _toml(d: dict, prefix: str = "") -> str:
    """Just enough TOML writing for scenario dicts (tables, arrays of tables, inline tables)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v, False))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v) and k == "masters":
            tables.append((k, v, True))
        else:
            lines.append(f"{k} = {val(v)}")
    for k, v, many in tables:
        for item in v if many else [v]:
            lines.append(f"\n[[{prefix}{k}]]" if many else f"\n[{prefix}{k}]")
            lines += [f"{kk} = {val(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


def _cpu_s(pid: int) -> float:
    ticks = os.sysconf("SC_CLK_TCK")
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / ticks


def run_up(scenario: Path, out: Path, duration_s: float, bare_rate_hz: float | None = None) -> dict:
    """`teleop up` with a bare loop beside it; per-station loop stats, CPU %, RSS, recording size."""
    router = free_tcp_endpoint()
    cmd = [
        sys.executable,
        "-m",
        "teleop.cli",
        "--log-level",
        "WARNING",
        "up",
        str(scenario),
        "--out",
        str(out),
        "--duration",
        str(duration_s),
        "--router",
        router,
        "--run-id",
        out.name,
    ]
    up = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bare = None
    cpu: dict[str, float] = {}
    if bare_rate_hz:
        time.sleep(2.0)  # the router is up by now; the bare loop runs alongside the stations
        bare = _peer(
            "bare",
            "--router",
            router,
            "--control-rate",
            str(bare_rate_hz),
            "--duration",
            str(duration_s),
            "--out",
            str(out / "bare_loop.json"),
        )
    # sample the stations' CPU time over the run from /proc, and their children's (each one's Rerun worker)
    pids: dict[str, int] = {}
    t_first: dict[str, tuple[float, float]] = {}
    deadline = time.monotonic() + duration_s + 120
    while up.poll() is None and time.monotonic() < deadline:
        listing = subprocess.run(
            ["pgrep", "-af", "--", f"--run-id {out.name}"], capture_output=True, text=True
        ).stdout
        for line in listing.splitlines():
            pid_s, c = line.split(" ", 1)
            for role in ("master", "copilot", "slave"):
                if f"-m {role}_station" in c:
                    pids[role] = int(pid_s)
        for role in ("master", "copilot", "slave"):
            if role in pids and f"{role}_rerun_worker" not in pids:
                children = subprocess.run(
                    ["pgrep", "-P", str(pids[role])], capture_output=True, text=True
                ).stdout.split()
                if children:
                    pids[f"{role}_rerun_worker"] = int(children[0])
        for role, pid in pids.items():
            try:
                now_cpu = _cpu_s(pid)
            except (FileNotFoundError, ProcessLookupError):
                continue
            if role not in t_first:
                t_first[role] = (time.monotonic(), now_cpu)
            t0, c0 = t_first[role]
            if time.monotonic() > t0:
                cpu[role] = 100.0 * (now_cpu - c0) / (time.monotonic() - t0)
        time.sleep(0.5)
    output = up.communicate(timeout=120)[0]
    if up.returncode != 0:
        raise RuntimeError(f"teleop up failed ({up.returncode}):\n{output[-3000:]}")
    m = json.loads((out / "metrics.json").read_text())
    workers = {k.removesuffix("_rerun_worker"): v for k, v in cpu.items() if k.endswith("_rerun_worker")}
    cpu = {k: v for k, v in cpu.items() if not k.endswith("_rerun_worker")}
    res = {"loop": m["loop"], "cpu_percent": cpu, "cpu_percent_rerun_worker": workers, "delay": m["delay"]}
    rss, rss_worker, ready = {}, {}, {}
    for role in ("master", "copilot", "slave"):
        f = out / "signals" / f"{role}.json"
        if f.exists():
            meta = msgspec.json.decode(f.read_bytes())["meta"]
            ready[role] = meta.get("ready_after_exec_s")  # exec → liveliness token, waiting for t0
            rss[role] = meta.get("peak_rss_mb")
            rss_worker[role] = meta.get("rerun_worker_peak_rss_mb")  # the station's Rerun worker process
    res["ready_after_exec_s"] = ready
    res["rss_mb"] = rss
    res["rss_mb_rerun_worker"] = rss_worker
    rec = out / "recording.rrd"
    res["rerun_mb_per_min"] = rec.stat().st_size / 1e6 / (duration_s / 60.0) if rec.exists() else None
    if bare is not None:
        bare.wait(timeout=60)
        b = json.loads((out / "bare_loop.json").read_text())
        v = np.asarray(b["loop"], dtype=np.float64).reshape(-1, 4)
        from common.metrics import longest_run

        res["bare"] = {
            "jitter_us": pct(v[:, 0], 1e-3),
            "overrun_ratio": float(np.mean(v[:, 2])) if len(v) else None,
            "max_consecutive_overruns": longest_run(v[:, 2] > 0),
            "ticks": int(len(v)),
            "realtime_priority": int(b.get("realtime_priority") or 0),
        }
    return res


def bench_exec_baseline(repeats: int = 5) -> dict:
    """The baseline of a station's time to readiness: exec of this interpreter to the exit of a process
    that imports what every station needs (numpy, zenoh, msgspec) and nothing else (seconds)."""
    code = "import msgspec, numpy, zenoh"
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO_ROOT)
        walls.append(time.perf_counter() - t)
    return pct(np.asarray(walls))


def bench_steps_alone(scenario: Path, duration_s: float) -> dict:
    """Each station's step compute with nothing else to wait for: `scenario` (the 1 kHz full run's) in the
    offline runner (one process, simulated time, the stations stepped one after another, no recording),
    with the collector frozen and off as in the real loop (common.runtime). A step there also delivers what
    it publishes into the other stations' links (decoding included), where `teleop up` hands it to Zenoh,
    so this is the step's own work with a little more, and nothing of other loops, the router or the Zenoh
    threads that share the CPUs inside `teleop up`."""
    from common.metrics import loop_stats
    from common.runtime import collector_off
    from common.signals import read_signals
    from teleop.offline import run_offline

    s = msgspec.structs.replace(load_scenario(scenario), duration_s=duration_s)
    with tempfile.TemporaryDirectory() as tmp:
        with collector_off():
            run_offline(s, Path(tmp), rerun=False)
        stations = read_signals(tmp)
    keep = ("step_us_p50", "step_us_p99", "step_cpu_us_p50", "step_cpu_us_p99")
    return {role: {k: loop_stats(st)[k] for k in keep} for role, st in stations.items()}


def bench_offline(duration_s: float, repeats: int = 3) -> dict:
    """The offline triple-pilot run without recording, `repeats` times: the median run's facts, and
    every run's wall time (one run on this VM varies by up to ±25 %)."""
    from teleop.offline import run_offline

    s = msgspec.structs.replace(load_scenario(SCENARIO), duration_s=duration_s)
    runs = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            runs.append(run_offline(s, Path(tmp), rerun=False))
    runs.sort(key=lambda r: r["wall_s"])
    return runs[len(runs) // 2] | {"runs_wall_s": [r["wall_s"] for r in runs]}


TRAIN_TARGET_S = 120.0
"""Issue target: one agent trained at the paper's budget within this wall time."""


def training_times(train_steps: int | None = None) -> tuple[dict, dict]:
    """Both agents trained once each in this bench (`teleop.train.time_training`: the paper's budget unless
    `train_steps` is given, the paper reward, seed 0, nothing saved) and the force estimator's fit measured
    here (3 training trials per material generated in PyBullet, then one fit); beside them, the wall times
    `teleop train` recorded when the shipped models were trained (models/*.json), for reference.

    Returns (train_s, the two training runs in full)."""
    from teleop.train import time_training

    runs = {agent: time_training(agent, train_steps) for agent in ("ddpg1", "ddpg2")}
    out: dict = {agent: r["wall_s"] for agent, r in runs.items()} | {"force": None}
    out["source"] = {
        "ddpg": f"measured in this bench: one training run per agent, {runs['ddpg1']['steps']} steps",
    }
    meta = REPO_ROOT / "models" / "ddpg_training.json"
    if meta.exists():
        d = json.loads(meta.read_text())

        def wall(agent: str) -> float | None:
            runs = d.get(agent, {}).get("rewards", {})
            walls = [r.get("wall_s") for r in runs.values() if isinstance(r, dict) and r.get("wall_s")]
            return float(max(walls)) if walls else None

        out["recorded"] = {"ddpg1": wall("ddpg"), "ddpg1_age": wall("ddpg_age"), "ddpg2": wall("arbitration")}
        out["source"]["recorded"] = "models/ddpg_training.json (slowest reward variant per agent)"
    hist = REPO_ROOT / "models" / "history_training.json"
    if hist.exists():
        out.setdefault("recorded", {})["history"] = json.loads(hist.read_text())["history_lstsq"]["wall_s"]
        out["source"]["history"] = "models/history_training.json (teleop train history)"
    from slave_station.trials import generate_trials
    from teleop.force_eval import dataset, fit_estimator, trial_settings

    d = dataset(generate_trials(3, seed=0, s=trial_settings()))
    _, fit_s = fit_estimator(d, np.ones(len(d["y"]), dtype=bool), 0)
    out["force"] = fit_s
    out["source"]["force"] = "measured in this bench: one fit on 3 trials per material"
    return out, runs


# ---------------------------------------------------------------- the whole bench


def run_bench(
    out_dir: Path,
    *,
    loop_s: float = 60.0,
    transport_s: float = 10.0,
    scaling_s: float = 10.0,
    offline_s: float = 20.0,
    train_steps: int | None = None,
    write_doc: bool = True,
) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "runs"
    tmp.mkdir(exist_ok=True)
    t_start = time.monotonic()
    res: dict = {"provenance": {"git_sha": git_sha(), "packages": package_versions(), "cpus": os.cpu_count()}}
    log.info("bench: parts")
    res["parts_us"] = bench_parts()
    log.info("bench: transport")
    res["transport_100hz"] = bench_transport(100.0, transport_s)
    res["transport_1khz"] = bench_transport(1000.0, transport_s)
    for rate_hz, key in ((100.0, "delay_100hz"), (1000.0, "delay_1khz")):
        delayed = bench_transport(rate_hz, transport_s, delay_s=0.5)
        res[key] = {
            "error_ms": pct(np.asarray(delayed["ours_samples_us"]) * 1e-3),
            "transport_us": delayed.get("ours_transport_us"),
            "release_late_us": delayed.get("ours_release_late_us"),
        }
    res["delay_error_ms"] = res["delay_100hz"]["error_ms"]  # the contract's figure: the paper's rate
    res["exec_baseline_s"] = bench_exec_baseline()
    log.info("bench: full runs at 100 Hz and 1 kHz")
    res["up_100hz"] = run_up(_scenario_file(tmp, 100.0), tmp / "up_100hz", max(10.0, loop_s / 3), 100.0)
    res["up_1khz"] = run_up(_scenario_file(tmp, 1000.0), tmp / "up_1khz", loop_s, 1000.0)
    res["alone_1khz"] = bench_steps_alone(_scenario_file(tmp, 1000.0), max(2.0, loop_s / 6))
    log.info("bench: offline")
    res["offline"] = bench_offline(offline_s)
    log.info("bench: scaling")
    res["scaling"] = []
    for n_m, n_c in ((2, 1), (4, 2), (8, 4)):
        r = run_up(_scenario_file(tmp, 1000.0, n_m, n_c), tmp / f"scale_{n_m}m{n_c}c", scaling_s)
        res["scaling"].append(
            {"masters": n_m, "copilots": n_c}
            | {k: r.get(k) for k in ("loop", "cpu_percent", "cpu_percent_rerun_worker")}
        )
    log.info("bench: training both agents")  # last: it imports torch into this process
    res["train_s"], res["training"] = training_times(train_steps)
    res["bench_wall_s"] = time.monotonic() - t_start
    summary = contract_summary(res)
    res = summary | res
    (out_dir / "bench.json").write_text(json.dumps(res, indent=1))
    if write_doc:
        write_benchmarks_md(res, out_dir)
    return res


def contract_summary(res: dict) -> dict:
    """The bench.json keys other tools rely on (issue contract)."""

    def step(run: dict, role: str) -> dict:
        lp = run["loop"].get(role) or {}
        return {"p50": lp.get("step_us_p50"), "p99": lp.get("step_us_p99")}

    k1, k100 = res["up_1khz"], res["up_100hz"]
    s = {}
    for role in ("slave", "master", "copilot"):
        s[f"{role}_step_us"] = step(k1, role)
        s[f"{role}_step_us_100hz"] = step(k100, role)
    loops = [lp for lp in k1["loop"].values() if lp]
    s["loop_1khz"] = {
        "jitter_us_p99": max(lp["start_lateness_us_p99"] for lp in loops),
        "overrun_ratio": max(lp["overrun_ratio"] for lp in loops),
        "max_consecutive_overruns": max(lp["max_consecutive_overruns"] for lp in loops),
        "bare_overrun_ratio": k1["bare"]["overrun_ratio"],
        "bare_jitter_us_p99": k1["bare"]["jitter_us"]["p99"],
    }
    t = res["transport_1khz"]
    s["transport"] = {
        "ours_us_p50": t["ours_us"]["p50"],
        "ours_us_p99": t["ours_us"]["p99"],
        "raw_us_p50": t["raw_us"]["p50"],
        "raw_us_p99": t["raw_us"]["p99"],
        "ratio_p50": t.get("ratio_p50"),
        "added_us_p99": t.get("added_us_p99"),
    }
    s["delay_error_ms_p99"] = res["delay_error_ms"]["p99"]
    s["delay_error_ms_p99_1khz"] = res["delay_1khz"]["error_ms"]["p99"]  # beside the contract's 100 Hz
    s["train_s"] = res["train_s"]
    s["offline_realtime_factor"] = res["offline"]["realtime_factor"]
    s["rss_mb"] = k100["rss_mb"]
    s["rss_mb_rerun_worker"] = k100.get("rss_mb_rerun_worker", {})
    s["rss_mb_total_up"] = sum(v for v in k100["rss_mb"].values() if v) + sum(
        v for v in s["rss_mb_rerun_worker"].values() if v
    )
    s["rerun_mb_per_min_100hz"] = k100["rerun_mb_per_min"]
    s["ready_after_exec_s"] = k100.get("ready_after_exec_s", {})
    return s


TARGETS = {
    "step p99 at 1 kHz (µs, each station)": ("<=", 300.0),
    "overrun ratio at 1 kHz vs bare loop": ("<= 2x bare", None),
    "consecutive overruns at 1 kHz": ("<", 20),
    "transport ratio at p50": ("<=", 1.5),
    "transport added at p99 (µs)": ("<=", 300.0),
    "delay error p99 (ms)": ("<=", 1.0),
    "offline real-time factor": (">=", 50.0),
    "exec to readiness (s, each station)": ("<=", 2.0),
}


def miss_bounds(res: dict, cpu_total: float) -> list[str]:
    """One sentence per missed target on what bounds it, from the figures of this bench run."""
    out = []
    parts, k1k, n_cpu = res["parts_us"], res["up_1khz"]["loop"], res["provenance"]["cpus"]
    L = res["loop_1khz"]
    roles = ("master", "copilot", "slave")
    worker_cpu = res["up_1khz"].get("cpu_percent_rerun_worker") or {}
    workers = f" and their Rerun workers (nice 10) {sum(worker_cpu.values()):.0f} %" if worker_cpu else ""
    wall = {r: (k1k.get(r) or {}).get("step_us_p99") for r in roles}
    cpu = {r: (k1k.get(r) or {}).get("step_cpu_us_p99") for r in roles}
    alone = res.get("alone_1khz") or {}
    alone_text = (
        " Alone (the offline runner in this bench, no other loop or thread beside it) the steps take"
        + " / ".join(
            f" {r} {alone[r]['step_cpu_us_p50']:.0f} / {alone[r]['step_cpu_us_p99']:.0f}"
            for r in roles
            if (alone.get(r) or {}).get("step_cpu_us_p99") is not None
        )
        + " µs of CPU (p50 / p99)."
        if alone
        else ""
    )
    if any(v is None or v > 300 for v in wall.values()):
        out.append(
            "Step p99 at 1 kHz: wall "
            + " / ".join(f"{r} {wall[r]:.0f}" for r in roles if wall[r] is not None)
            + " µs against CPU time "
            + " / ".join(f"{r} {cpu[r]:.0f}" for r in roles if cpu[r] is not None)
            + f" µs. The three stations use {cpu_total:.0f} % CPU of {n_cpu}00 %{workers}, beside the"
            " router, the launcher, the bare loop and the Zenoh threads; "
            + (
                "the loop threads ran under SCHED_FIFO, so no normal thread preempts a step, and what the"
                " wall figure adds to the CPU figure is time waiting for a CPU held by another station's"
                f" loop ({len(roles)} real-time loops on {n_cpu} CPUs) or for the GIL held by one of the"
                " station's own threads (Zenoh callbacks; the signal segments are encoded by the loop"
                " thread itself, after each step, and their writer thread only writes bytes)."
                if all(
                    (k1k.get(r) or {}).get("realtime_priority")
                    and (k1k.get(r) or {}).get("realtime_left_after_ticks") is None
                    for r in roles
                )
                else "what the wall figure adds to the CPU figure is time spent preempted."
            )
            + alone_text
            + " Where the CPU figure itself is above 300 µs it is the"
            " step's own work: a full IK solve takes"
            f" {parts['ik_full_solve']['p50']:.0f} µs at once (spread over two ticks here), the"
            f" slave's 1 kHz physics step (one substep, the motors and the sensors)"
            f" {parts['physics_step_1000hz']['p50']:.0f} µs while moving in free air and"
            f" {parts['physics_step_1000hz_in_contact']['p50']:.0f} µs holding the pen 3 mm in the"
            " surface (the task makes and breaks contact along its circle)."
        )
    bare = max(L["bare_overrun_ratio"], 1e-4)
    if L["overrun_ratio"] > 2 * bare or L["max_consecutive_overruns"] >= 20:
        out.append(
            f"Overruns at 1 kHz: worst station {L['overrun_ratio']:.4f} (longest run"
            f" {L['max_consecutive_overruns']}) against the bare loop's"
            f" {L['bare_overrun_ratio']:.4f}: an overrun is a step ending a whole period late, so"
            " these are the same waits as above (and a step whose own CPU time exceeds the period), which"
            " the bare loop, doing no work, mostly escapes."
        )
    tr = res["transport"]
    if tr["ratio_p50"] is not None and tr["ratio_p50"] > 1.5:
        h = parts["thread_handoff"]
        out.append(
            f"Transport ratio {tr['ratio_p50']:.2f} at p50: ours adds"
            f" {tr['ours_us_p50'] - tr['raw_us_p50']:.0f} µs to raw's {tr['raw_us_p50']:.0f} µs. Our path"
            " hands each sample from the Zenoh callback thread to the station's loop thread, and that"
            f" hand-off alone (`thread_handoff`, timed here) costs {h['p50']:.0f} µs p50 /"
            f" {h['p99']:.0f} µs p99 on this machine; decoding, validation and the link add the rest."
        )
    for key, rate in (("delay_100hz", "100 Hz"), ("delay_1khz", "1 kHz")):
        dl = res[key]
        d, tr_us, late_us = dl["error_ms"], dl["transport_us"], dl["release_late_us"]
        if d["p99"] is None or d["p99"] <= 1.0:
            continue
        split = ""
        if tr_us is not None and late_us is not None:
            split = (
                f" It is the sum of the transport to the receiver's Zenoh callback, p50 / p99"
                f" {tr_us['p50']:.0f} / {tr_us['p99']:.0f} µs (the machine and Zenoh: the link sits at the"
                f" receiver, so the network adds to the injected delay, DESIGN.md §1), and the link's own"
                f" release lateness, p50 / p99 {late_us['p50']:.0f} / {late_us['p99']:.0f} µs."
            )
        out.append(
            f"Delay error at {rate}, p99 {d['p99']:.2f} ms (p50 {d['p50']:.2f} ms).{split} A release is"
            " met by a timed wait without spinning, so its lateness is the machine's wake-up latency,"
            " which preemption stretches."
        )
    o = res["offline"]
    if o["realtime_factor"] is not None and o["realtime_factor"] < 50:
        robot_us = parts["ik_physics_100hz"]["p50"]
        out.append(
            f"Offline speed {o['realtime_factor']:.1f}×: at the paper's 100 Hz the slave's IK (every"
            f" tick) and four 2.5 ms physics steps take {robot_us:.0f} µs of each 10 ms tick on their"
            f" own, so with every other part free the offline runner could not pass"
            f" {1e4 / robot_us:.0f}×; the stations' Python work is the rest. Fewer physics steps or a"
            " slower IK would change the experiment itself."
        )
    for agent, r in (res.get("training") or {}).items():
        if r["wall_s"] > TRAIN_TARGET_S * r["steps"] / r["budget_steps"]:
            out.append(
                f"Training {agent}: {r['wall_s']:.0f} s for {r['steps']} steps, a step (the env step and one"
                f" SB3 DDPG update of batch {r['settings']['batch_size']}) p50 / p99"
                f" {r['step_ms']['p50']:.2f} / {r['step_ms']['p99']:.2f} ms; the update is torch's"
                " per-call overhead on networks of a few dozen weights, not arithmetic."
            )
    return out


def write_benchmarks_md(res: dict, out_dir: Path) -> Path:
    """docs/benchmarks.md from a bench result, with a latency and a jitter plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    docs = DOC.parent
    docs.mkdir(exist_ok=True)
    offline_runs = " / ".join(f"{w:.2f}" for w in res["offline"].get("runs_wall_s", []))

    def rt_text(r: str) -> str:
        lp = res["up_1khz"]["loop"].get(r) or {}
        left = lp.get("realtime_left_after_ticks")
        return f"{r} {lp.get('realtime_priority', 0)}" + (f" (left after {left} ticks)" if left else "")

    rt_priorities = " / ".join(rt_text(r) for r in ("master", "copilot", "slave"))
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    for i, key in enumerate(("transport_100hz", "transport_1khz")):
        t = res[key]
        for name in ("raw", "ours"):
            x = np.sort(np.asarray(t[f"{name}_samples_us"]))
            if x.size:
                ax[i].plot(x, np.linspace(0, 1, x.size), label=f"{name} (p50 {np.median(x):.0f} µs)")
        ax[i].set_xscale("log")
        ax[i].set_xlabel("one-way latency (µs)")
        ax[i].set_title(key.replace("transport_", "transport at "))
        ax[i].legend()
    ax[0].set_ylabel("CDF")
    fig.tight_layout()
    fig.savefig(docs / "bench_transport.png", dpi=110)
    plt.close(fig)

    s = res
    L = s["loop_1khz"]
    tr = s["transport"]

    def f(v, nd=1):
        return "n/a" if v is None else f"{v:.{nd}f}"

    d1k = res["delay_1khz"]["error_ms"]
    workers = s.get("rss_mb_rerun_worker") or {}

    def station_rss(role: str) -> float:
        """A station's peak RSS with its Rerun worker's (both processes are the station)."""
        own = s["rss_mb"].get(role)
        return 1e9 if own is None else own + (workers.get(role) or 0.0)

    def rss_text(role: str) -> str:
        w = workers.get(role)
        return f(s["rss_mb"].get(role), 0) + (f" + {f(w, 0)}" if w is not None else "")

    def pq(d: dict | None, nd: int) -> str:
        return "n/a" if not d else f"{f(d['p50'], nd)} / {f(d['p99'], nd)}"

    delay_rows = "\n".join(
        f"| {rate} | {pq(res[k]['error_ms'], 3)} | {pq(res[k]['transport_us'], 0)}"
        f" | {pq(res[k]['release_late_us'], 0)} |"
        for k, rate in (("delay_100hz", "100 Hz"), ("delay_1khz", "1 kHz"))
    )

    def verdict(ok):
        return "met" if ok else "**missed**"

    steps = [s[f"{r}_step_us"]["p99"] for r in ("master", "copilot", "slave")]
    ready = s.get("ready_after_exec_s") or {}
    budget = all(r["steps"] == r["budget_steps"] for r in res["training"].values())
    rows = [
        (
            "step p99 at 1 kHz (µs): master / copilot / slave",
            " / ".join(f(v, 0) for v in steps),
            "≤ 300",
            verdict(all(v is not None and v <= 300 for v in steps)),
        ),
        (
            "overrun ratio at 1 kHz (worst station) vs bare loop",
            f"{f(L['overrun_ratio'], 4)} vs {f(L['bare_overrun_ratio'], 4)}",
            "≤ 2× bare",
            verdict(L["overrun_ratio"] <= 2 * max(L["bare_overrun_ratio"], 1e-4)),
        ),
        (
            "longest run of consecutive overruns at 1 kHz",
            str(L["max_consecutive_overruns"]),
            "< 20",
            verdict(L["max_consecutive_overruns"] < 20),
        ),
        (
            "loop start jitter p99 at 1 kHz (µs), worst station vs bare",
            f"{f(L['jitter_us_p99'], 0)} vs {f(L['bare_jitter_us_p99'], 0)}",
            "—",
            "",
        ),
        (
            "transport ours / raw at p50 (1 kHz)",
            f"{f(tr['ratio_p50'], 2)} ({f(tr['ours_us_p50'], 0)} vs {f(tr['raw_us_p50'], 0)} µs)",
            "≤ 1.5",
            verdict(tr["ratio_p50"] is not None and tr["ratio_p50"] <= 1.5),
        ),
        (
            "transport added at p99 (µs, 1 kHz)",
            f"{f(tr['added_us_p99'], 0)} ({f(tr['ours_us_p99'], 0)} vs {f(tr['raw_us_p99'], 0)})",
            "≤ 300",
            verdict(tr["added_us_p99"] is not None and tr["added_us_p99"] <= 300),
        ),
        (
            "measured delay − 0.5 s injected, p99 (ms), 100 Hz",
            f(s["delay_error_ms_p99"], 2),
            "≤ 1",
            verdict(s["delay_error_ms_p99"] is not None and s["delay_error_ms_p99"] <= 1.0),
        ),
        (
            "same at 1 kHz",
            f(d1k["p99"], 2),
            "≤ 1",
            verdict(d1k["p99"] is not None and d1k["p99"] <= 1.0),
        ),
        (
            "offline experiment speed (× real time)",
            f(s["offline_realtime_factor"], 1),
            "≥ 50",
            verdict(s["offline_realtime_factor"] >= 50),
        ),
        (
            "one agent's training at the paper's budget (s): DDPG1 / DDPG2",
            " / ".join(f(res["training"][a]["wall_s"], 0) for a in ("ddpg1", "ddpg2"))
            + ("" if budget else f" (for {res['training']['ddpg1']['steps']} steps: not the budget)"),
            f"≤ {TRAIN_TARGET_S:.0f}",
            verdict(all(res["training"][a]["wall_s"] <= TRAIN_TARGET_S for a in ("ddpg1", "ddpg2")))
            if budget
            else "not measured at the budget",
        ),
        (
            "force estimator fit (s)",
            f(s["train_s"]["force"], 2),
            "≤ 2",
            verdict(s["train_s"]["force"] is not None and s["train_s"]["force"] <= 2.0),
        ),
        (
            "peak RSS master / copilot / slave (MB), station + its Rerun worker",
            " / ".join(rss_text(r) for r in ("master", "copilot", "slave")),
            "≤ 300 / 300 / 500",
            verdict(
                station_rss("master") <= 300 and station_rss("copilot") <= 300 and station_rss("slave") <= 500
            ),
        ),
        (
            "exec to readiness (s), `teleop up` at 100 Hz: master / copilot / slave vs bare imports",
            " / ".join(f(ready.get(r), 2) for r in ("master", "copilot", "slave"))
            + f" vs {f(res['exec_baseline_s']['p50'], 2)}",
            "≤ 2",
            verdict(all((ready.get(r) or 1e9) <= 2.0 for r in ("master", "copilot", "slave"))),
        ),
        (
            "Rerun recording at 100 Hz (MB per minute)",
            f(s["rerun_mb_per_min_100hz"], 1),
            "≤ 50",
            verdict((s["rerun_mb_per_min_100hz"] or 1e9) <= 50),
        ),
    ]
    parts = "\n".join(f"| {k} | {f(v['p50'])} | {f(v['p99'])} |" for k, v in res["parts_us"].items())
    k100 = res["up_100hz"]["loop"]
    k1k = res["up_1khz"]["loop"]
    alone = res.get("alone_1khz") or {}

    def alone_cell(role: str) -> str:
        a = alone.get(role) or {}
        return f"{f(a.get('step_cpu_us_p50'), 0)} / {f(a.get('step_cpu_us_p99'), 0)}"

    def cpu_text(run: dict, role: str) -> str:
        """A station's CPU %, with its Rerun worker's after a plus where it was measured."""
        w = (run.get("cpu_percent_rerun_worker") or {}).get(role)
        return f(run["cpu_percent"].get(role), 0) + (f" (+{f(w, 0)})" if w is not None else "")

    loops = "\n".join(
        f"| {role} | {f(k100[role]['step_us_p50'], 0)} / {f(k100[role]['step_us_p99'], 0)} | "
        f"{f(k1k[role]['step_us_p50'], 0)} / {f(k1k[role]['step_us_p99'], 0)} | "
        f"{f(k1k[role].get('step_cpu_us_p50'), 0)} / {f(k1k[role].get('step_cpu_us_p99'), 0)} | "
        f"{alone_cell(role)} | "
        f"{f(k1k[role]['rate_hz'], 0)} | "
        f"{f(k1k[role]['overrun_ratio'], 4)} | {k1k[role]['max_consecutive_overruns']} | "
        f"{cpu_text(res['up_1khz'], role)} |"
        for role in ("master", "copilot", "slave")
        if k100.get(role) and k1k.get(role)
    )
    scaling = "\n".join(
        f"| {r['masters']} | {r['copilots']} | "
        + " | ".join(
            f"{f((r['loop'].get(role) or {}).get('step_us_p99'), 0)}"
            for role in ("master", "copilot", "slave")
        )
        + f" | {f(max((lp or {}).get('overrun_ratio', 0) for lp in r['loop'].values()), 4)} | "
        + " / ".join(cpu_text(r, role) for role in ("master", "copilot", "slave"))
        + " |"
        for r in res["scaling"]
    )
    cpu_total = sum(v for v in res["up_1khz"]["cpu_percent"].values() if v)
    bounds = "\n".join(f"- {b}" for b in miss_bounds(res, cpu_total)) or "Every target above is met."
    train = "; ".join(
        f"{a.upper()} {f(r['wall_s'])} s for {r['steps']} steps (a step p50 / p99"
        f" {f(r['step_ms']['p50'], 2)} / {f(r['step_ms']['p99'], 2)} ms)"
        for a, r in res["training"].items()
    )
    recorded = ", ".join(
        f"{k} {f(v)} s" if v is not None else f"{k}: not recorded"
        for k, v in (s["train_s"].get("recorded") or {}).items()
    )
    text = (
        f"""# Benchmarks

Generated by `teleop bench --out {out_dir}` (git {res["provenance"]["git_sha"][:12]},
{res["provenance"]["cpus"]} CPUs, {time.strftime("%Y-%m-%d")}); do not edit by hand. Every figure is a
median (p50) and p99 on this machine, each beside a baseline measured in the same bench run.
The bench took {res["bench_wall_s"]:.0f} s.

## Targets

| figure | measured | target | |
|---|---|---|---|
"""
        + "\n".join(f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows)
        + f"""

## Station loops inside a full `teleop up` (step compute µs p50 / p99)

| station | 100 Hz | 1 kHz | 1 kHz, CPU time | 1 kHz alone, CPU time | rate at 1 kHz (Hz) | overrun ratio \
| longest run | CPU % |
|---|---|---|---|---|---|---|---|---|
{loops}

Step compute is wall time from the tick's start to the end of the station's step; "CPU time" is the
loop thread's own CPU time over the same step (`time.thread_time_ns`), so the difference is time the step
spent preempted or waiting for the GIL. "Alone" is the same scenario's steps in the offline runner in this
bench (one process, the stations one after another, no recording, the collector off as in the loop): each
step's own compute, plus handing what it publishes to the other stations' links in that process, with no
other loop, router or Zenoh thread beside it. "Longest run" is the longest run
of consecutive overruns, "CPU %"
the station process's own CPU use at 1 kHz, its Rerun worker's in brackets (here and in the scaling
table).

Bare loop at 1 kHz beside it (same sleep-then-spin, no work): overrun ratio
{f(res["up_1khz"]["bare"]["overrun_ratio"], 4)}, start jitter p50 / p99
{f(res["up_1khz"]["bare"]["jitter_us"]["p50"], 0)} / {f(res["up_1khz"]["bare"]["jitter_us"]["p99"], 0)} µs,
longest overrun run {res["up_1khz"]["bare"]["max_consecutive_overruns"]}.
Loop threads at 1 kHz ran under SCHED_FIFO priority (0: the normal scheduler; `common.runtime`):
{rt_priorities}, bare loop {res["up_1khz"]["bare"].get("realtime_priority", 0)}.

## Parts of a tick, each timed alone (µs)

| part | p50 | p99 |
|---|---|---|
{parts}

## Transport: our input path vs raw zenoh-python, interleaved (µs)

| rate | raw p50 / p99 | ours p50 / p99 | ratio p50 | added p99 |
|---|---|---|---|---|
"""
        + "\n".join(
            f"| {name} | {f(res[k]['raw_us']['p50'], 0)} / {f(res[k]['raw_us']['p99'], 0)} | "
            f"{f(res[k]['ours_us']['p50'], 0)} / {f(res[k]['ours_us']['p99'], 0)} | "
            f"{f(res[k].get('ratio_p50'), 2)} | "
            f"{f(res[k].get('added_us_p99'), 0)} |"
            for name, k in (("100 Hz", "transport_100hz"), ("1 kHz", "transport_1khz"))
        )
        + f"""

![latency CDFs](bench_transport.png)

Both paths end in the same receiver process (raw: the Zenoh callback; ours: the station loop that the
callback wakes), in alternating 0.5 s blocks from one publisher process, so they share the machine and
that process's interpreter; a raw p99 above ours means the callback thread itself was held up.

Measured delay with 0.5 s injected, minus 0.5 s, and its two parts (transport to the receiver's callback,
then the link's release after the delay; p50 / p99):

| rate | delay error (ms) | transport (µs) | release lateness (µs) |
|---|---|---|---|
{delay_rows}

## Scaling at 1 kHz (step p99 µs)

| masters | co-pilots | master | copilot | slave | worst overrun ratio | CPU % m / c / s |
|---|---|---|---|---|---|---|
{scaling}

## Other figures

- offline `teleop experiment` (triple pilot, no recording): {f(res["offline"]["simulated_s"], 0)} s
  simulated in {f(res["offline"]["wall_s"], 2)} s = {f(res["offline"]["realtime_factor"], 1)}× real time
  (median of {len(res["offline"].get("runs_wall_s", [0]))} runs of {offline_runs} s);
- one training run per agent in this bench (`teleop.train.time_training`: the paper reward, seed 0,
  the settings `teleop train` uses; the paper's budget is 20 × 2000 steps): {train}; the force
  estimator's fit {f(s["train_s"]["force"], 2)} s; recorded by `teleop train` when the shipped models were
  trained (models/*.json, for reference): {recorded};
- peak RSS of `teleop up` as a whole (three stations and their Rerun workers):
  {f(s["rss_mb_total_up"], 0)} MB.

## What bounds the misses

{bounds}
"""
    )
    DOC.write_text(text)
    return DOC


def register(subparsers) -> None:
    b = subparsers.add_parser(
        "bench", help="speed and memory benchmarks → DIR/bench.json, docs/benchmarks.md"
    )
    b.add_argument("--out", required=True)
    b.add_argument("--loop-s", type=float, default=60.0, help="seconds of the 1 kHz full run")
    b.add_argument("--transport-s", type=float, default=10.0)
    b.add_argument("--scaling-s", type=float, default=10.0)
    b.add_argument(
        "--quick",
        action="store_true",
        help="short runs (smoke test; figures are not for reporting, so docs/benchmarks.md is left alone)",
    )
    b.add_argument("--no-doc", action="store_true", help="do not rewrite docs/benchmarks.md")
    b.add_argument(
        "--console",
        action="store_true",
        help="only the live pilot's part (teleop/bench_console.py) → DIR/bench_console.json, "
        "docs/bench_console.md unless --no-doc",
    )
    b.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    if args.console:  # the live pilot: input latency and a flooding page, in headless Chromium
        from teleop import bench_console

        return bench_console.main([args.out] + ([] if args.no_doc else ["--doc"]))
    if args.quick:
        kw = {"loop_s": 4.0, "transport_s": 2.0, "scaling_s": 3.0, "offline_s": 3.0, "train_steps": 400}
    else:
        kw = {"loop_s": args.loop_s, "transport_s": args.transport_s, "scaling_s": args.scaling_s}
    res = run_bench(Path(args.out), write_doc=not (args.no_doc or args.quick), **kw)
    keys = (
        "slave_step_us",
        "master_step_us",
        "copilot_step_us",
        "loop_1khz",
        "transport",
        "delay_error_ms_p99",
        "delay_error_ms_p99_1khz",
        "offline_realtime_factor",
        "rss_mb",
        "ready_after_exec_s",
    )
    print(json.dumps({k: res[k] for k in keys}, indent=1))
    return 0
