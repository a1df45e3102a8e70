"""Issue 19: a person drives a master from the browser console, in a real headless Chromium (Playwright).

One `teleop up` run of a single live master (no co-pilot, so the slave follows the pilot alone) is driven
through its page: hold Space and drag, release the clutch, let go of the enable, e-stop and reset, a second
tab refused and then taking over, that tab closed while engaged. Every claim is then checked in the
recorded signals, in station ticks: the pilot's command follows the drag exactly (scale 1), the slave's
tool follows it after the delay, releasing or closing the tab takes the pilot out of the fusion at the
first tick after the station had it, the page shows the slave only as the backward link delivered it, and
`teleop experiment RUN_DIR` reproduces X_mc bit for bit. The security checks (token, Origin) go to the same
running console with a plain HTTP and WebSocket client.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from harness import need_chromium

from common.signals import read_signals
from common.zenoh_net import free_tcp_endpoint
from teleop.snapshot import chromium_path

ROOT = Path(__file__).resolve().parent.parent
DURATION_S = 45.0
DELAY_S = 0.5
DT_NS = 10_000_000
RUNNING_RE = re.compile(r"\[(\w+)\].*t0 = (\d+); running")

SCENARIO = f"""
name = "console_test"
duration_s = {DURATION_S}
control_rate_hz = 100
warmup_s = 1.0

[link]
forward_delay_s = {DELAY_S}
backward_delay_s = {DELAY_S}

[[masters]]
source = "console"

[copilot]
enabled = false

[restoration]
mode = "history_lstsq"

[console]
port = 0
"""


def _wait(predicate, timeout_s: float, what: str) -> None:
    """A functional bound: `what` must happen, however slow the machine (the run's length is the limit)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _security_checks(url: str) -> dict:
    """A wrong token gets 401 (page) or 403 (WebSocket handshake), a foreign Origin 403: server up."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    base, token = url.split("/pilot/")[0], url.split("token=")[1]
    out = {}
    try:
        urllib.request.urlopen(url.replace(token, "x" + token[1:]), timeout=10)
        out["page_bad_token"] = 200
    except urllib.error.HTTPError as exc:
        out["page_bad_token"] = exc.code
    out["page_good_token"] = urllib.request.urlopen(url, timeout=10).status
    ws = base.replace("http", "ws") + "/ws/master_1?token="
    for name, token_used, origin in (
        ("ws_bad_token", "nope", base),
        ("ws_bad_origin", token, "https://evil.example"),
    ):
        try:
            with connect(ws + token_used, origin=origin, open_timeout=10):
                out[name] = 101
        except InvalidStatus as exc:
            out[name] = exc.response.status_code
    return out


@pytest.fixture(scope="module")
def driven(tmp_path_factory) -> dict:
    """Run, drive and record; what the page saw and did comes back with the run folder."""
    need_chromium()
    from playwright.sync_api import sync_playwright

    tmp = tmp_path_factory.mktemp("console")
    scenario, out, log = tmp / "console_test.toml", tmp / "run", tmp / "up.log"
    scenario.write_text(SCENARIO)
    cmd = [sys.executable, "-m", "teleop.cli", "up", str(scenario), "--out", str(out), "--run-id", "console"]
    with log.open("w") as f:
        up = subprocess.Popen(
            [*cmd, "--router", free_tcp_endpoint()], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT
        )
    try:
        urls = out / "live" / "urls.json"
        _wait(lambda: urls.exists() or up.poll() is not None, 120, "the console's URL")
        _wait(lambda: {m[0] for m in RUNNING_RE.findall(log.read_text())} >= {"master", "slave"}, 120, "t0")
        url = json.loads(urls.read_text())["master_1"]
        facts = {"security": _security_checks(url)}
        with sync_playwright() as p:
            marker = f"--teleop-console-test={os.getpid()}"  # an unknown switch Chromium ignores, to find it
            browser = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox", marker])
            page = browser.new_page(viewport={"width": 1000, "height": 760})
            page.goto(url)
            page.wait_for_function(
                "window.teleopConsole.view && window.teleopConsole.view.slave", timeout=60_000
            )
            box = page.locator("#plane").bounding_box()
            cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.keyboard.down("Space")  # engage: the slave approaches the pilot's start, then the drag
            time.sleep(3.0)
            page.mouse.move(cx, cy)
            page.mouse.down()
            for k in range(1, 61):
                page.mouse.move(cx - k, cy - 0.5 * k)  # 60 px left, 30 up: +y, +x in the world
                time.sleep(0.03)
            time.sleep(1.0)
            page.mouse.up()  # clutch open
            time.sleep(1.5)
            page.keyboard.up("Space")  # released
            time.sleep(1.0)
            page.keyboard.down("Space")
            time.sleep(1.0)
            page.click("#estop")
            page.wait_for_function("window.teleopConsole.view.slave.estop === true", timeout=20_000)
            time.sleep(0.5)
            page.click("#reset")
            page.wait_for_function("window.teleopConsole.view.slave.estop === false", timeout=20_000)
            time.sleep(2.0)
            cdp = page.context.new_cdp_session(page)  # the page's script stalls: its heartbeat stops
            cdp.send("Debugger.enable")
            cdp.send("Debugger.pause")
            time.sleep(1.0)
            cdp.send("Debugger.resume")
            time.sleep(1.0)
            page.keyboard.up("Space")
            second = browser.new_page()
            second.goto(url)
            second.wait_for_function("window.teleopConsole.status === 'refused'", timeout=20_000)
            second.click("#takeover")
            page.wait_for_function("window.teleopConsole.status === 'taken_over'", timeout=20_000)
            second.wait_for_function("window.teleopConsole.view !== null", timeout=20_000)
            second.keyboard.down("Space")
            time.sleep(1.0)
            facts["views"] = page.evaluate("window.teleopConsole.views")
            # The browser dies while the tab is engaged, with no chance to say goodbye (a closed tab releases
            # the hold on its way out: blur, hidden); its socket closes under it.
            subprocess.run(["pkill", "-KILL", "-f", marker], check=False)
            time.sleep(1.0)
        facts["drive_done_ns"] = time.time_ns()
        assert up.wait(timeout=DURATION_S + 120) == 0, log.read_text()[-4000:]
    finally:
        if up.poll() is None:
            up.kill()
    facts["out"] = out
    facts["events"] = [json.loads(line) for line in (out / "live" / "master_1.events.jsonl").open()]
    return facts


def _master(out: Path):
    m = read_signals(out)["master"]
    t, rows = m.get("master_1_sample")
    return m, t, rows


def test_a_wrong_token_or_origin_is_refused(driven) -> None:
    assert driven["security"] == {
        "page_bad_token": 401,
        "page_good_token": 200,
        "ws_bad_token": 403,
        "ws_bad_origin": 403,
    }
    counts = read_signals(driven["out"])["master"].meta["console"]["pilots"]["master_1"]
    assert (
        counts["refused_unauthorized"] == 2 and counts["refused_second_tab"] == 1 and counts["takeovers"] == 1
    )
    assert counts["rejected"] == {}  # the page itself never sent a bad frame


def test_the_command_follows_the_drag_and_the_slave_follows_after_the_delay(driven) -> None:
    """Scale 1: over each stroke (enable held, pointer pressed, heartbeat fresh) the pilot's command moves
    exactly as the device samples those ticks consumed (the drag stays below the speed limit; on a busy
    machine a late heartbeat may split the drag into strokes, each starting where the command was). Held
    still afterwards, the slave's tool gets there a delay later."""
    m, t, rows = _master(driven["out"])
    _, cmd = m.get("master_1")
    stroke = (rows[:, 0] >= 0) & (rows[:, 5] == 1.0) & (rows[:, 6] == 0.0) & (rows[:, 1] <= 0.1)
    released = (rows[:, 0] >= 0) & (rows[:, 5] == 0.0)
    first_release = int(np.argmax(released & (np.cumsum(stroke) > 0)))  # Space let go after the drag
    edges = np.flatnonzero(np.diff(np.r_[0, stroke[:first_release].astype(int), 0]))
    runs = list(zip(edges[::2], edges[1::2] - 1, strict=True))
    total = 0.0
    for k0, k1 in runs:
        device = rows[k1, 2:5] - rows[k0, 2:5]
        assert np.allclose(cmd[k1] - cmd[k0], device, atol=1e-9), (k0, k1, cmd[k1] - cmd[k0], device)
        total += float(np.linalg.norm(device))
    assert total > 0.02, (total, runs)  # the drag is ~34 mm
    k1 = runs[-1][1]
    _, fused = m.get("master_fused")
    t_ee, ee = read_signals(driven["out"])["slave"].get("ee")
    at = t_ee.searchsorted(t[k1] + int((DELAY_S + 0.45) * 1e9))
    assert np.linalg.norm(ee[at] - fused[k1, [0, 3, 6]]) < 0.005, (ee[at], fused[k1])


def test_releasing_the_hold_or_closing_the_tab_leaves_the_fusion_at_the_next_tick(driven) -> None:
    """The event the server logged (after handing it over) → the first master tick at or after it has the
    pilot out: in ticks, from the recorded signals, not in wall time."""
    m, t, rows = _master(driven["out"])
    _, engaged = m.get("engaged")
    ev = driven["events"]
    samples = [e for e in ev if "seq" in e]
    releases = [b for a, b in zip(samples, samples[1:], strict=False) if a["enable"] and not b["enable"]]
    closed = [e for e in ev if e.get("event") == "closed"]
    assert releases and closed
    for e in releases:
        k = int(t.searchsorted(e["recv_ns"]))
        assert rows[k, 0] >= e["seq"] and not engaged[k, 0], (k, rows[k], e)
        held = np.flatnonzero((rows[:k, 0] >= 0) & (rows[:k, 5] == 1.0) & (rows[:k, 1] <= 0.1))
        assert engaged[held[-1], 0]  # the last tick with the hold on (and a fresh heartbeat) was engaged
    k = int(t.searchsorted(closed[-1]["recv_ns"]))
    assert (rows[k:, 0] == -1).all() and not engaged[k:, 0].any(), rows[k]  # gone from that tick on
    # Before, the tab was engaged while it held Space with a fresh heartbeat (a killed browser may still
    # say goodbye, a blur, or stop beating a little before its socket closes: both release it earlier).
    held = np.flatnonzero((rows[:k, 0] >= 0) & (rows[:k, 5] == 1.0) & (rows[:k, 1] <= 0.1))
    assert engaged[held[-1], 0]


def test_a_heartbeat_more_than_100_ms_late_releases_the_pilot_at_that_tick(driven) -> None:
    """No tick with a sample older than the timeout has the pilot in. The page's script stalled for a second
    (its socket open): the first tick of that stall has the pilot out, the tick before still in, and the
    first tick with a fresh sample again has the pilot back (Space is still held)."""
    m, t, rows = _master(driven["out"])
    _, engaged = m.get("engaged")
    late = (rows[:, 0] >= 0) & (rows[:, 1] > 0.1)
    assert not engaged[late, 0].any()
    edges = np.flatnonzero(np.diff(np.r_[0, late.astype(int), 0]))  # starts and ends of the late runs
    runs = list(zip(edges[::2], edges[1::2], strict=True))
    # The stall: the longest with the hold on just before (a busy machine adds short ones; a tab in the
    # background, once the second opens, beats once a second with its hold released).
    held = [r for r in runs if rows[r[0] - 1, 5] == 1.0]
    k, end = max(held, key=lambda r: r[1] - r[0])
    assert end - k > 50, runs
    assert engaged[k - 1, 0] and not engaged[k, 0] and engaged[end, 0], rows[k - 1 : k + 1]


def test_the_page_shows_the_slave_only_as_the_backward_link_delivered_it(driven) -> None:
    """Each view's tool pose is the slave's own recorded pose at the state's sample time; the master had it
    a backward delay after the slave sent it (± 1 tick), and the page drew it no earlier than that."""
    slave = read_signals(driven["out"])["slave"]
    t_ee, ee = slave.get("ee")
    t0 = slave.meta["t0_ns"]
    views = [v for v in driven["views"] if v["view"]["slave"]]
    assert len(views) > 200
    for v in views:
        st = v["view"]["slave"]
        sample_ns = t0 + round(st["sample_t_s"] * 1e9)
        k = int(t_ee.searchsorted(sample_ns))
        assert t_ee[k] == sample_ns and np.array_equal(ee[k], st["ee_m"])
        assert v["t_ms"] - v["view"]["t0_ms"] - st["sample_t_s"] * 1e3 >= (DELAY_S - 0.01) * 1e3
    # The master had each state the injected backward delay after the slave published it, never earlier, and
    # typically within a tick of it (a busy machine may deliver a message late, as a real network would:
    # that adds to the lag, never takes from it); never earlier than a delay after its sample either.
    states = [v["view"]["slave"] for v in views]
    link = np.array([st["backward_delay_s"] for st in states])
    assert link.min() >= DELAY_S - 1e-3 and np.median(link - DELAY_S) <= 0.01, (link.min(), np.median(link))
    assert link.max() <= DELAY_S + 0.1, link.max()  # a functional bound: delivered, not lost in a queue
    lags = np.array([st["received_t_s"] - st["sample_t_s"] for st in states])
    assert lags.min() >= DELAY_S - 0.01, lags.min()


def test_estop_latches_at_the_slave_and_the_reset_resumes_without_a_jump(driven) -> None:
    slave = read_signals(driven["out"])["slave"]
    t_e, estop = slave.get("estop_received")
    assert estop[0, 0] == 1.0 and estop[-1, 0] == 0.0
    t_reset = t_e[np.argmax(estop[:, 0] == 0.0)]
    t_ee, ee = slave.get("ee")
    after = t_ee > t_reset
    speed = np.linalg.norm(np.diff(ee[after], axis=0), axis=1) / (DT_NS * 1e-9)
    assert speed.max() < 0.25 * 1.1, speed.max()  # [safety] max_ee_speed_m_s, never a jump
    m, _, _ = _master(driven["out"])
    _, own = m.get("master_1")
    assert np.linalg.norm(np.diff(own, axis=0), axis=1).max() <= 0.25 * 0.01 + 1e-12


def test_the_recorded_session_replays_to_the_same_fused_command_bit_for_bit(driven, tmp_path) -> None:
    cmd = [sys.executable, "-m", "teleop.cli", "experiment", str(driven["out"]), "--out", str(tmp_path / "r")]
    res = subprocess.run([*cmd, "--no-rerun", "--no-plots"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    live, replay = read_signals(driven["out"])["master"], read_signals(tmp_path / "r")["master"]
    for name in ("master_fused", "master_1", "engaged"):
        (ta, va), (tb, vb) = live.get(name), replay.get(name)
        assert np.array_equal(ta, tb) and np.array_equal(va, vb), name


COPILOT_SCENARIO = """
name = "console_copilot_test"
duration_s = 30.0
[[masters]]
tremor_m = 1e-4
[copilot]
enabled = true
source = "console"
[restoration]
mode = "history_lstsq"
[arbitration]
mode = "unknown_target"
[console]
port = 0
"""


def test_a_live_copilot_sees_the_slave_undelayed_and_is_counted_engaged(tmp_path) -> None:
    """The co-pilot station hosts its live pilot's console; beside the robot, it hears the slave over the LAN:
    each view's state was received within a tick of its sample time, and the slave names the co-pilot
    among the engaged pilots while Space is held. The session replays offline bit for bit."""
    need_chromium()
    from playwright.sync_api import sync_playwright

    scenario, out, log = tmp_path / "copilot.toml", tmp_path / "run", tmp_path / "up.log"
    scenario.write_text(COPILOT_SCENARIO)
    cmd = [sys.executable, "-m", "teleop.cli", "up", str(scenario), "--out", str(out), "--run-id", "cp"]
    cmd += ["--router", free_tcp_endpoint()]
    with log.open("w") as f:
        up = subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
    try:
        urls = out / "live" / "urls.json"
        _wait(lambda: urls.exists() or up.poll() is not None, 120, "the console's URL")
        url = json.loads(urls.read_text())["copilot_1"]
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
            page = browser.new_page()
            page.goto(url)
            page.wait_for_function("window.teleopConsole.view?.slave", timeout=120_000)
            page.keyboard.down("Space")
            page.wait_for_function(
                "window.teleopConsole.view.slave.engaged.includes('copilot')", timeout=20_000
            )
            time.sleep(3.0)  # past the metrics' warm-up, so the replay below has ticks to measure
            views = page.evaluate("window.teleopConsole.views")
            browser.close()
        up.terminate()  # the rest of the run is not needed: it stops as on Ctrl-C, and writes its signals
        up.wait(timeout=60)
    finally:
        if up.poll() is None:
            up.kill()
    lags = [
        v["view"]["slave"]["received_t_s"] - v["view"]["slave"]["sample_t_s"]
        for v in views
        if v["view"]["slave"]
    ]
    # Undelayed: a tick and a little in the median, and never near the masters' 0.5 s backward link (one
    # view of 83 took 13.6 ms on a loaded machine, so the worst view is held to a tenth of a second).
    assert len(lags) > 10 and float(np.median(np.abs(lags))) <= 0.01 + 0.002, sorted(lags, key=abs)[-5:]
    assert max(abs(x) for x in lags) < 0.1, max(lags, key=abs)
    # Replayed offline, each station at its own recorded ticks: the co-pilot's X_cpf bit for bit.
    cmd = [sys.executable, "-m", "teleop.cli", "experiment", str(out), "--out", str(tmp_path / "replay")]
    res = subprocess.run([*cmd, "--no-rerun", "--no-plots"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    live, replay = read_signals(out)["copilot"], read_signals(tmp_path / "replay")["copilot"]
    for name in ("copilot_filtered", "copilot_1", "copilot_1_sample"):
        (ta, va), (tb, vb) = live.get(name), replay.get(name)
        assert np.array_equal(ta, tb) and np.array_equal(va, vb), name
    assert live.get("copilot_1_sample")[1][:, 5].any()  # the pilot did hold enable
