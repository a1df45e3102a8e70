"""`teleop console-snapshot SCENARIO --out PNG`: a picture of the live console, made by a command.

Runs the scenario as `teleop up` (its own router port, the console on any free port) and drives its first
live master from the system's Chromium (Playwright, headless, downloads nothing): a scripted pilot holds
Space, presses on its own command and keeps the pointer on the moving target for a few seconds, then the
page is captured. The run itself goes to a temporary folder.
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

log = logging.getLogger(__name__)

FOLLOW_S = 8.0
"""How long the scripted pilot follows the target before the picture."""
RUN_S = 25.0


def _canvas_xy(page, p_m) -> tuple[float, float]:
    """Page coordinates of a world point, through the page's own mapping (`toCanvas`)."""
    x, y, w, h = page.evaluate("(p) => [...toCanvas(p), canvas.width, canvas.height]", p_m)
    box = page.locator("#plane").bounding_box()
    return box["x"] + x * box["width"] / w, box["y"] + y * box["height"] / h


def capture(scenario: Path, out_png: Path, timeout_s: float = 120.0) -> None:
    from playwright.sync_api import sync_playwright

    from common.zenoh_net import free_tcp_endpoint
    from teleop.snapshot import chromium_path

    browser_path = chromium_path()
    if browser_path is None:
        raise RuntimeError("needs Chromium (apt-get install chromium)")
    with tempfile.TemporaryDirectory(prefix="console-snapshot-") as tmp:
        run = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "teleop.cli", "up", str(scenario), "--out", str(run)]
        cmd += ["--duration", str(RUN_S), "--router", free_tcp_endpoint(), "--run-id", "snapshot"]
        env = os.environ | {"TELEOP_CONSOLE_PORT": "0"}
        with open(Path(tmp) / "up.log", "w") as f:
            up = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
        try:
            urls = run / "live" / "urls.json"
            deadline = time.monotonic() + timeout_s
            while not urls.exists():
                if up.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the run did not start its console: see {Path(tmp) / 'up.log'}")
                time.sleep(0.1)
            url = next(iter(json.loads(urls.read_text()).values()))
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=browser_path, args=["--no-sandbox"])
                page = browser.new_page(viewport={"width": 1000, "height": 740})
                page.goto(url)
                page.wait_for_function("window.teleopConsole.view?.slave", timeout=timeout_s * 1e3)
                page.keyboard.down("Space")
                own = page.evaluate("window.teleopConsole.view.own_m")
                page.mouse.move(*_canvas_xy(page, own))
                page.mouse.down()
                end = time.monotonic() + FOLLOW_S
                while time.monotonic() < end:
                    target = page.evaluate("window.teleopConsole.view.target_m")
                    page.mouse.move(*_canvas_xy(page, target), steps=2)
                    time.sleep(0.05)
                out_png.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(out_png))
                page.mouse.up()
                page.keyboard.up("Space")
                browser.close()
        finally:
            up.terminate()
            up.wait(timeout=60)
    log.info("console picture in %s", out_png)


def register(subparsers) -> None:
    p = subparsers.add_parser("console-snapshot", help="a picture of the live console, driven by a script")
    p.add_argument("scenario")
    p.add_argument("--out", required=True, help="PNG file")
    p.set_defaults(func=lambda args: capture(Path(args.scenario), Path(args.out)) or 0)
