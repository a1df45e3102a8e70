"""`teleop snapshot RUN_DIR`: open a run's recording in Rerun's real web viewer and take a screenshot.

The recording is served by the `rerun` CLI (`--serve-web`: the web viewer over HTTP, the recording over
gRPC) and opened in Chromium, driven by Playwright for Python with the system's browser
(`executable_path`, never a downloaded one) and software WebGL (SwiftShader). Everything the viewer reports
about the recording through the browser console, at warning level and up, is returned: a recording the
viewer cannot fully show (a component of the wrong Arrow type, an entity it cannot decode) says so there.
`IGNORED_CONSOLE` lists the viewer-internal messages that say nothing about the recording.

Needs the `snapshot` extra (`pip install -e ".[snapshot]"`: playwright) and a Chromium
(`apt-get install chromium`).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.zenoh_net import free_tcp_endpoint

log = logging.getLogger(__name__)

IGNORED_CONSOLE = (
    # wasm-bindgen's glue, and the viewer's URL options this page does not set
    re.compile(r"using deprecated parameters for the initialization function"),
    re.compile(r'found 0 values for "(notebook|persist)" query'),
    # no GPU here: WebGPU has no adapter, WebGL runs on SwiftShader (the software rasterizer)
    re.compile(r"^No available adapters\.?$"),
    re.compile(r"Software rasterizer detected"),
    # window commands the web backend does not implement (decorations, transparency, user attention)
    re.compile(r"Unhandled egui viewport command: \w+"),
    # the welcome screen's examples manifest comes from the network, which a test machine does not have
    re.compile(r"Failed to load examples"),
    re.compile(r"^Failed to load resource: net::ERR_NAME_NOT_RESOLVED$"),
    re.compile(r"^TypeError: Failed to fetch\s+at __wbg_fetch_"),
)
"""The viewer-internal console messages that say nothing about the recording."""

VIEWPORT = {"width": 1600, "height": 1000}
ERROR_RGB = (236, 0, 79)
"""The viewer's error red: the "!" it draws on a view's tab when that view cannot show something (a "no
transform path", a visualizer error). Those errors are drawn on the canvas and never reach the console, so
the screenshot is searched for this exact colour (measured from rerun-sdk 0.41's web viewer; no colour of
common.viz_style is it)."""
ERROR_ICON_MIN_PX = 30  # the icon is ~118 px of it at this viewport
STABLE_FRAMES = 2  # consecutive identical screenshots, `settle_s` apart, that make the viewer ready


@dataclass
class ViewerReport:
    """What the viewer said while showing a recording, and where its screenshot went."""

    problems: list[str] = field(default_factory=list)  # warnings and errors about the recording
    ignored: list[str] = field(default_factory=list)  # viewer-internal messages (IGNORED_CONSOLE)
    loaded: bool = False  # the viewer started and its picture settled within the timeout
    screenshot: Path | None = None
    server_log: str = ""  # what `rerun --serve-web` printed
    error_px: int = 0  # pixels of the viewer's error red (ERROR_RGB) in the final screenshot


def chromium_path() -> str | None:
    """The system's Chromium, if any (Debian's package installs `chromium`)."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


def _wait_port(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"rerun --serve-web exited with {proc.returncode}")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"rerun --serve-web not listening on {port} after {timeout_s:.0f} s")


def show_recording(
    rrd: Path,
    screenshot: Path | None = None,
    *,
    settle_s: float = 3.0,
    timeout_s: float = 240.0,
) -> ViewerReport:
    """Serve `rrd` with Rerun's web viewer, open it in Chromium, collect what the viewer reports, and take
    a screenshot once the picture has settled (STABLE_FRAMES identical screenshots `settle_s` apart;
    software WebGL draws a frame in seconds, more on a busy machine)."""
    from playwright.sync_api import sync_playwright

    from common.rerun_log import rerun_cli

    browser_path = chromium_path()
    if browser_path is None:
        raise FileNotFoundError("no Chromium found (apt-get install chromium)")
    grpc_port = web_port = _port(free_tcp_endpoint())
    while web_port == grpc_port:
        web_port = _port(free_tcp_endpoint())
    env = {**os.environ, "CI": "1", "RUST_LOG": "warn"}
    cmd = [*rerun_cli(), str(rrd), "--serve-web", "--port", str(grpc_port)]
    cmd += ["--web-viewer-port", str(web_port)]
    server_log = tempfile.TemporaryFile(mode="w+")  # read back at the end: a pipe nobody reads could fill
    server = subprocess.Popen(cmd, env=env, stdout=server_log, stderr=subprocess.STDOUT, text=True)
    report = ViewerReport()
    try:
        _wait_port(web_port, server, 30.0)
        _wait_port(grpc_port, server, 30.0)
        url = f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp://127.0.0.1:{grpc_port}/proxy"
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=browser_path,
                args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"],
            )
            try:
                page = browser.new_page(viewport=VIEWPORT)
                messages: list[tuple[str, str]] = []
                page.on("console", lambda m: messages.append((m.type, m.text)))
                page.on("pageerror", lambda e: messages.append(("error", f"page error: {e}")))
                page.goto(url, timeout=timeout_s * 1e3)
                # Ready once the viewer has started and its picture stops changing: the recording has
                # streamed in and every view is drawn (the viewer repaints only on change).
                deadline = time.monotonic() + timeout_s
                last, stable = b"", 0
                while time.monotonic() < deadline and stable < STABLE_FRAMES:
                    page.wait_for_timeout(settle_s * 1e3)
                    started = any("App started" in text for _, text in messages)
                    shot = page.screenshot()
                    stable = stable + 1 if started and shot == last else 0
                    last = shot
                report.loaded = stable >= STABLE_FRAMES
                if screenshot is not None:
                    screenshot.parent.mkdir(parents=True, exist_ok=True)
                    screenshot.write_bytes(last)
                    report.screenshot = screenshot
                report.error_px = _count_rgb(last, ERROR_RGB)
                if report.error_px >= ERROR_ICON_MIN_PX:
                    report.problems.append(
                        f"error: a view shows the viewer's error icon ({report.error_px} px of {ERROR_RGB}):"
                        ' open its "!" in the viewer for the message'
                    )
                for kind, text in messages:
                    if kind not in ("warning", "error"):
                        continue
                    internal = any(p.search(text) for p in IGNORED_CONSOLE)
                    (report.ignored if internal else report.problems).append(f"{kind}: {text}")
            finally:
                browser.close()
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        server_log.seek(0)
        report.server_log = server_log.read()
        server_log.close()
    return report


def _count_rgb(png: bytes, rgb: tuple[int, int, int]) -> int:
    """How many pixels of a PNG have exactly this colour."""
    import io

    import numpy as np
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    return int(np.all(a == np.asarray(rgb, dtype=a.dtype), axis=2).sum())


def register(subparsers) -> None:
    p = subparsers.add_parser("snapshot", help="recording in Rerun's web viewer: screenshot, warnings")
    p.add_argument("run_dir", help="a run folder with recording.rrd (or an .rrd file)")
    p.add_argument("--out", default=None, help="PNG path (default RUN_DIR/viewer.png)")
    p.add_argument("--settle-s", type=float, default=3.0, help="seconds between the screenshots compared")
    p.set_defaults(func=cmd_snapshot)


def cmd_snapshot(args) -> int:
    import sys

    src = Path(args.run_dir)
    rrd = src if src.suffix == ".rrd" else src / "recording.rrd"
    if not rrd.is_file():
        print(f"teleop: no recording at {rrd}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else rrd.parent / "viewer.png"
    try:
        report = show_recording(rrd, out, settle_s=args.settle_s)
    except ModuleNotFoundError:
        print('teleop: snapshot needs playwright: pip install -e ".[snapshot]"', file=sys.stderr)
        return 2
    except (FileNotFoundError, RuntimeError, TimeoutError) as exc:
        print(f"teleop: snapshot failed: {exc}", file=sys.stderr)
        return 1
    for line in report.problems:
        print(f"viewer {line}", file=sys.stderr)
    print(f"screenshot {out} ({len(report.problems)} viewer warnings or errors about the recording)")
    return 1 if report.problems else 0
