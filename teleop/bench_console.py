"""The live pilot's latency and a flooding page: `teleop bench --console` (docs/bench_console.md).

Two `teleop up` runs of a live-console scenario (one master live, one synthetic, the co-pilot synthetic, 100
Hz, 0.5 s each way), each driven by a scripted pilot in the system's Chromium that keeps the pointer moving
on a circle (every move is a sample). The second run's page also floods its WebSocket at
`FLOOD_PER_S` messages a second (the console's rate limit refuses most as `too_fast`). From the recordings:

- input → master tick: from the page's timestamp of a sample to the first master tick that consumed it
  (split at the server's receive time); the goal is p99 ≤ one period + 5 ms;
- input → slave: to the slave's first step after the command of that tick was released, minus the
  injected forward delay, beside the floor the two tick grids impose (the waits for the master's tick and
  for the slave's step alone, measured);
- baselines in the same run: a bare WebSocket echo from the same page (half its round trip) and raw Zenoh
  (`teleop.bench.bench_transport`'s raw figure);
- the flood: the master's overrun ratio and step p99 with and without it; and the same with a plain
  WebSocket client on the pilot's connection at 50 and `FLOOD_PER_S` messages a second (a page here
  reaches about half that rate).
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

import numpy as np

from common.provenance import repo_path
from common.signals import read_signals

log = logging.getLogger(__name__)

FLOOD_PER_S = 10_000
DRIVE_S = 20.0
RUN_S = 40.0
ECHOES = 500
GOAL_EXTRA_MS = 5.0

_SCENARIO = """
name = "bench_console"
duration_s = {duration}
control_rate_hz = 100
[link]
forward_delay_s = 0.5
backward_delay_s = 0.5
[[masters]]
source = "console"
[[masters]]
tremor_m = 1e-4
[copilot]
enabled = true
[restoration]
mode = "history_lstsq"
[arbitration]
mode = "unknown_target"
[console]
port = 0
"""

_DRIVE_JS = """
async ([driveMs, floodPerS]) => {
  const S = window.teleopConsole, canvas = document.getElementById("plane");
  const r = canvas.getBoundingClientRect();
  const cx = r.left + r.width / 2, cy = r.top + r.height / 2;
  let flood = null, flooded = 0;
  if (floodPerS > 0) {  // a page gone wild: a batch every 10 ms, valid samples but far too many
    const head = '{"type":"sample","seq":';
    const tail = ',"t_ms":0,"x":0.55,"y":0.1,"z":0.2,"enable":true,"drag":false}';
    const start = performance.now();
    // Catches up when its timer fires late, so the rate holds on average, as fast as the socket takes it.
    flood = setInterval(() => {
      const due = Math.min(2000, floodPerS * (performance.now() - start) / 1000 - flooded);
      for (let i = 0; i < due && S.ws.bufferedAmount < 1e6; i++) {
        S.ws.send(head + (S.seq++) + tail);
        flooded++;
      }
    }, 10);
  }
  return await new Promise((done) => {
    const t0 = performance.now();
    const step = () => {
      const t = (performance.now() - t0) / 1000;
      const ev = new PointerEvent("pointermove",
        {clientX: cx + 60 * Math.sin(t), clientY: cy + 60 * Math.cos(t), bubbles: true});
      canvas.dispatchEvent(ev);
      if (performance.now() - t0 < driveMs) requestAnimationFrame(step);
      else { if (flood) clearInterval(flood); done([S.sent, flooded, (performance.now() - t0) / 1000]); }
    };
    requestAnimationFrame(step);
  });
}
"""

_ECHO_JS = """
async ([n, token]) => {
  const ws = new WebSocket(`ws://${location.host}/echo?token=${encodeURIComponent(token)}`);
  await new Promise((ok) => { ws.onopen = ok; });
  const out = [];
  for (let i = 0; i < n; i++) {
    const t = performance.now();
    await new Promise((ok) => { ws.onmessage = ok; ws.send(String(t)); });
    out.push((performance.now() - t) / 2);
    await new Promise((ok) => setTimeout(ok, 20));
  }
  ws.close();
  return out;
}
"""


def _pct(x) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if not x.size:
        return {"p50": None, "p99": None, "n": 0}
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "n": int(x.size)}


def _start_up(out: Path) -> tuple[subprocess.Popen, str]:
    """`teleop up` of the bench scenario into `out`; (the process, master_1's console URL) once it serves."""
    from common.zenoh_net import free_tcp_endpoint

    scenario = out.parent / f"{out.name}.toml"
    scenario.write_text(_SCENARIO.format(duration=RUN_S))
    cmd = [sys.executable, "-m", "teleop.cli", "--log-level", "WARNING", "up", str(scenario)]
    cmd += ["--out", str(out), "--router", free_tcp_endpoint(), "--run-id", out.name]
    with open(out.parent / f"{out.name}.log", "w") as f:
        up = subprocess.Popen(cmd, cwd=repo_path("."), stdout=f, stderr=subprocess.STDOUT)
    urls = out / "live" / "urls.json"
    deadline = time.monotonic() + 120
    while not urls.exists():
        if up.poll() is not None or time.monotonic() > deadline:
            up.kill()
            raise RuntimeError(f"the bench run did not start its console: {out.parent / out.name}.log")
        time.sleep(0.1)
    time.sleep(3.0)  # t0 follows the console by about START_MARGIN_S
    return up, json.loads(urls.read_text())["master_1"]


def _drive(out: Path, flood_per_s: int) -> dict:
    """One run, driven (and flooded): the page's figures; the recording stays in `out`."""
    from playwright.sync_api import sync_playwright

    from teleop.snapshot import chromium_path

    up, url = _start_up(out)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1000, "height": 740})
            page.goto(url)
            page.wait_for_function("window.teleopConsole.view?.slave", timeout=120_000)
            page.keyboard.down("Space")
            box = page.locator("#plane").bounding_box()
            page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2 + 60)
            page.mouse.down()
            sent, flooded, drive_s = page.evaluate(_DRIVE_JS, [DRIVE_S * 1e3, flood_per_s])
            echo_ms = page.evaluate(_ECHO_JS, [ECHOES, url.split("token=")[1]])
            page.mouse.up()
            page.keyboard.up("Space")
            browser.close()
        if up.wait(timeout=RUN_S + 120) != 0:
            raise RuntimeError(f"the bench run failed: {out.parent / out.name}.log")
    finally:
        if up.poll() is None:
            up.kill()
    return {"sent": sent, "flooded": flooded, "flood_per_s": flooded / drive_s, "echo_ms": echo_ms}


def _client(out: Path, rate_hz: float) -> dict:
    """A run whose pilot's tab is a plain WebSocket client sending valid samples at `rate_hz` (paced in 10 ms
    batches): the flood a browser page cannot produce here, the same connection a page has."""
    from websockets.sync.client import connect

    up, url = _start_up(out)
    base, token = url.split("/pilot/")[0], url.split("token=")[1]
    sent, start = 0, time.monotonic()
    try:
        with connect(base.replace("http", "ws") + f"/ws/master_1?token={token}", origin=base) as ws:
            while (elapsed := time.monotonic() - start) < DRIVE_S:
                for _ in range(int(rate_hz * elapsed) - sent):
                    ws.send(
                        f'{{"type":"sample","seq":{sent},"t_ms":{time.time_ns() * 1e-6},"x":0.55,"y":0.1,'
                        '"z":0.2,"enable":true,"drag":false}'
                    )
                    sent += 1
                time.sleep(0.01)
            sending_s = time.monotonic() - start
        if up.wait(timeout=RUN_S + 120) != 0:
            raise RuntimeError(f"the bench run failed: {out.parent / out.name}.log")
    finally:
        if up.poll() is None:
            up.kill()
    return {"sent": sent, "rate_hz": sent / sending_s}


def latencies(out: Path, forward_delay_s: float = 0.5) -> dict:
    """Input → master tick and input → slave step of every accepted sample of the run in `out` (ms)."""
    sig = read_signals(out)
    master, slave = sig["master"], sig["slave"]
    t_tick, rows = master.get("master_1_sample")
    period_ns = int(master.meta["loop"]["period_ns"])
    events = [json.loads(line) for line in (out / "live" / "master_1.events.jsonl").open()]
    samples = [e for e in events if "seq" in e]
    seq = rows[:, 0]
    best = np.maximum.accumulate(np.where(seq >= 0, seq, -1))  # the newest seq consumed by each tick
    t_release, delay = slave.get("forward_delay_s")
    send = t_release - np.round(delay[:, 0] * 1e9).astype(np.int64)
    t_grid, loop = slave.get("loop")
    slave_start = t_grid + loop[:, 0].astype(np.int64)  # each slave step's start
    to_tick, to_server, to_slave, floor = [], [], [], []
    for e in samples:
        k = int(np.searchsorted(best, e["seq"]))  # first tick whose consumed seq reached this one
        if k >= len(t_tick) or not np.isfinite(e["t_ms"]):
            continue
        page_ns = e["t_ms"] * 1e6
        tick = int(t_tick[k])
        to_tick.append((tick - page_ns) * 1e-6)
        to_server.append((e["recv_ns"] - page_ns) * 1e-6)
        j = int(np.searchsorted(send, tick))  # the command that tick published (its send follows the tick)
        if j >= len(send) or send[j] - tick >= period_ns:
            continue  # not published (the pilot's fusion was not sending) or not received
        i = int(np.searchsorted(slave_start, t_release[j]))
        if i >= len(slave_start):
            continue
        to_slave.append((slave_start[i] - page_ns) * 1e-6 - forward_delay_s * 1e3)
        floor.append(((tick - e["recv_ns"]) + (slave_start[i] - t_release[j])) * 1e-6)
    loop_m = master.meta["loop"]
    m = json.loads((out / "metrics.json").read_text())
    return {
        "input_to_master_tick_ms": _pct(to_tick),
        "input_to_server_ms": _pct(to_server),
        "input_to_slave_minus_delay_ms": _pct(to_slave),
        "tick_grid_floor_ms": _pct(floor),
        "period_ms": period_ns * 1e-6,
        "master_loop": m["loop"].get("master"),
        "master_ticks": loop_m["ticks"],
        "console": master.meta.get("console", {}).get("pilots", {}).get("master_1"),
    }


def bench_console(tmp: Path) -> dict:
    """Both runs (quiet page, flooding page) and their figures."""
    res = {}
    for name, flood in (("quiet", 0), ("flood", FLOOD_PER_S)):
        out = tmp / f"console_{name}"
        log.info("bench: live console, %s page", name)
        page = _drive(out, flood)
        r = latencies(out)
        r["page_sent"], r["flooded"], r["flood_per_s"] = page["sent"], page["flooded"], page["flood_per_s"]
        r["websocket_echo_one_way_ms"] = _pct(page["echo_ms"])
        res[name] = r
    q, f = res["quiet"]["master_loop"], res["flood"]["master_loop"]
    res["flood_vs_quiet"] = {
        "overrun_ratio": [q.get("overrun_ratio"), f.get("overrun_ratio")],
        "step_us_p99": [q["step_us_p99"], f["step_us_p99"]],
        "step_p99_ratio": f["step_us_p99"] / q["step_us_p99"],
        "overrun_ratio_ratio": (f["overrun_ratio"] / q["overrun_ratio"]) if q["overrun_ratio"] else None,
    }
    for name, rate in (("client_quiet", 50.0), ("client_flood", float(FLOOD_PER_S))):
        out = tmp / f"console_{name}"
        log.info("bench: live console, a plain client at %.0f msg/s", rate)
        sent = _client(out, rate)
        m = json.loads((out / "metrics.json").read_text())["loop"]["master"]
        counts = read_signals(out)["master"].meta["console"]["pilots"]["master_1"]
        res[name] = {"sent": sent["sent"], "sent_per_s": sent["rate_hz"], "master_loop": m, "console": counts}
    q, f = res["client_quiet"]["master_loop"], res["client_flood"]["master_loop"]
    res["client_flood_vs_quiet"] = {
        "overrun_ratio": [q.get("overrun_ratio"), f.get("overrun_ratio")],
        "step_us_p99": [q["step_us_p99"], f["step_us_p99"]],
        "step_p99_ratio": f["step_us_p99"] / q["step_us_p99"],
    }
    goal = res["quiet"]["period_ms"] + GOAL_EXTRA_MS
    p99 = res["quiet"]["input_to_master_tick_ms"]["p99"]
    res["goal_input_to_tick_p99_ms"] = goal
    res["goal_met"] = p99 is not None and p99 <= goal
    return res


def raw_zenoh_us(duration_s: float = 10.0) -> dict:
    """The raw Zenoh one-way latency at 100 Hz in this run (`teleop.bench.bench_transport`), µs."""
    from teleop.bench import bench_transport

    return bench_transport(100.0, duration_s)["raw_us"]


def _row(name: str, p: dict, unit: str = "ms") -> str:
    if p.get("p50") is None:
        return f"| {name} | – | – | 0 |"
    return f"| {name} | {p['p50']:.2f} {unit} | {p['p99']:.2f} {unit} | {p['n']} |"


def _client_rows(res: dict) -> list[str]:
    """The flood a page could not send here, from a plain WebSocket client on the pilot's connection."""
    cq, cf, cv = res["client_quiet"], res["client_flood"], res["client_flood_vs_quiet"]
    within = cv["step_p99_ratio"] <= 1.5 and (cv["overrun_ratio"][1] or 0) <= 1.5 * max(
        cv["overrun_ratio"][0] or 0, 1e-3
    )
    rejected = ", ".join(f"{n:,} as {r}" for r, n in sorted((cf["console"].get("rejected") or {}).items()))
    return [
        f"The same through a plain WebSocket client on the pilot's connection (no browser), "
        f"{cq['sent_per_s']:,.0f} against {cf['sent_per_s']:,.0f} msg/s:",
        "",
        "| master station | client at "
        f"{cq['sent_per_s']:,.0f} msg/s | client at {cf['sent_per_s']:,.0f} msg/s | flood / quiet |",
        "|---|---|---|---|",
        f"| overrun ratio | {cv['overrun_ratio'][0]:.4f} | {cv['overrun_ratio'][1]:.4f} | – |",
        f"| step p99 | {cv['step_us_p99'][0]:.0f} µs | {cv['step_us_p99'][1]:.0f} µs "
        f"| {cv['step_p99_ratio']:.2f} |",
        "",
        f"The console accepted {cf['console'].get('accepted', 0):,} of the flood and refused {rejected}; "
        + (
            "the station's overrun ratio and step p99 stayed within 1.5× of the quiet client's"
            if within
            else "the station's overrun ratio or step p99 went beyond 1.5× of the quiet client's"
        )
        + " (an overrun ratio below 0.001 counts as the quiet one's: 1.5× of none is none).",
        "",
    ]


def write_markdown(res: dict, path: Path) -> Path:
    """The report: every sentence that states a finding is computed from the figures beside it."""
    q, f, fv = res["quiet"], res["flood"], res["flood_vs_quiet"]
    goal, p99 = res["goal_input_to_tick_p99_ms"], q["input_to_master_tick_ms"]["p99"]
    raw = res["raw_zenoh_us"]
    lines = [
        "# Live pilot: console latency and a flooding page",
        "",
        f"Generated by `teleop bench --console --out OUT` at {res['git_sha'][:7]} "
        f"({res['cpus']} CPUs); method in `teleop/bench_console.py`. Four `teleop up` runs at "
        f"{1e3 / q['period_ms']:.0f} Hz, 0.5 s each way, two driven by a page, two by a plain WebSocket "
        "client; in the first two a scripted pilot in headless Chromium moves the "
        f"pointer on a circle (its samples: {q['console']['accepted']:,} accepted in the quiet run).",
        "",
        "| quiet page | p50 | p99 | samples |",
        "|---|---|---|---|",
        _row("page → console server (receipt)", q["input_to_server_ms"]),
        _row("page → first master tick that consumed it", q["input_to_master_tick_ms"]),
        _row("page → slave step executing it, minus the injected 0.5 s", q["input_to_slave_minus_delay_ms"]),
        _row("of which the two tick grids' waits (floor)", q["tick_grid_floor_ms"]),
        _row(
            "baseline: WebSocket echo from the same page (half the round trip)",
            q["websocket_echo_one_way_ms"],
        ),
        f"| baseline: raw Zenoh one-way at 100 Hz | {raw['p50'] * 1e-3:.2f} ms | {raw['p99'] * 1e-3:.2f} ms "
        "| – |",
        "",
        f"Input → master tick p99 {p99:.2f} ms against the goal of one period + {GOAL_EXTRA_MS:g} ms = "
        f"{goal:.1f} ms: {'met' if res['goal_met'] else 'missed by ' + format(p99 - goal, '.2f') + ' ms'}.",
        "",
        f"| master station | quiet page | page flooding ({f['flood_per_s']:,.0f} msg/s of the "
        f"{FLOOD_PER_S:,} asked) | flood / quiet |",
        "|---|---|---|---|",
        f"| overrun ratio | {fv['overrun_ratio'][0]:.4f} | {fv['overrun_ratio'][1]:.4f} | "
        + ("–" if fv["overrun_ratio_ratio"] is None else f"{fv['overrun_ratio_ratio']:.2f}")
        + " |",
        f"| step p99 | {fv['step_us_p99'][0]:.0f} µs | {fv['step_us_p99'][1]:.0f} µs | "
        f"{fv['step_p99_ratio']:.2f} |",
        "",
        f"The flooding page sent {f['flooded']:,} flood messages beside its own; the console accepted "
        f"{(f['console'] or {}).get('accepted', 0):,} and refused "
        + ", ".join(f"{n:,} as {r}" for r, n in sorted(((f["console"] or {}).get("rejected") or {}).items()))
        + ". "
        + (
            "Its step p99 stayed within 1.5× of the quiet run."
            if fv["step_p99_ratio"] <= 1.5
            else f"Its step p99 grew {fv['step_p99_ratio']:.2f}×, beyond the 1.5× bound."
        ),
        "",
        *_client_rows(res),
    ]
    path.write_text("\n".join(lines))
    return path


def main(argv: list[str] | None = None) -> int:
    """`teleop bench --console --out OUT` (or `python -m teleop.bench_console OUT [--doc]`): this part of the
    bench (OUT/bench_console.json; with --doc also docs/bench_console.md)."""
    import argparse

    from common.provenance import git_sha

    ap = argparse.ArgumentParser(prog="python -m teleop.bench_console")
    ap.add_argument("out", nargs="?", default=tempfile.mkdtemp())
    ap.add_argument("--doc", action="store_true", help="write docs/bench_console.md")
    ap.add_argument("--render", action="store_true", help="only write the doc from OUT/bench_console.json")
    args = ap.parse_args(argv)
    if args.render:
        res = json.loads((Path(args.out) / "bench_console.json").read_text())
        log.info("wrote %s", write_markdown(res, repo_path("docs/bench_console.md")))
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s [bench] %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = bench_console(out)
    res["raw_zenoh_us"] = raw_zenoh_us()
    res["git_sha"], res["cpus"] = git_sha(), os.cpu_count()
    (out / "bench_console.json").write_text(json.dumps(res, indent=1, default=lambda v: None))
    if args.doc:
        log.info("wrote %s", write_markdown(res, repo_path("docs/bench_console.md")))
    print(json.dumps({k: res[k] for k in ("flood_vs_quiet", "goal_input_to_tick_p99_ms", "goal_met")}))
    print(json.dumps({k: v for k, v in res["quiet"].items() if k.endswith("_ms")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
