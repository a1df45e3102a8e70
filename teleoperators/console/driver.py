"""The station side of the console: starts its server process, hands each tick's sample over, shows views.

`ConsoleDriver` owns the server process and the shared-memory slots of its pilots. `LiveFeed` is what the
station's loop calls around each step (`StationRuntime(feed=...)`): before the step it hands every live
pilot the latest sample its page sent (`LiveOperator.hand_over`, with the sample's age on the host clock)
and passes e-stop presses to the station; after the step it writes each pilot's view, at most
`view_rate_hz`, from what the station consumed. A recorded run replays through `RecordedFeed` instead.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import msgspec
import numpy as np

from teleoperators.console.config import ConsoleConfig
from teleoperators.live import LiveOperator, Sample, row_sample
from teleoperators.slot import BlobSlot, SampleSlot, SlotReading

log = logging.getLogger(__name__)

START_TIMEOUT_S = 60.0
"""The server process must say it listens within this long (imports on a busy machine)."""


class ConsoleError(RuntimeError):
    pass


class ConsoleDriver:
    """The console server of one station and its pilots' slots."""

    def __init__(
        self,
        pilots: list[LiveOperator],
        cfg: ConsoleConfig,
        run_dir: Path,
        hello: dict[str, dict],
        tls: dict | None = None,
        passwords: dict[str, str] | None = None,
        tls_names: tuple[str, ...] = (),
    ) -> None:
        """`tls` ({"cert", "key"} paths) and `passwords` (pilot → credential) come from the secure profile
        (`teleop certs`, `DIR/console/`); `tls_names`: the hosts its certificate is valid for."""
        if not cfg.loopback and tls is None:
            raise ConsoleError(
                f"console host {cfg.host!r} is not loopback: serving it beyond this machine needs the "
                "secure profile (--secure DIR), which gives TLS and per-pilot credentials"
            )
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.names = [p.name for p in pilots]
        self._tmp = Path(
            tempfile.mkdtemp(prefix="teleop-console-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
        )
        live = self.run_dir / "live"
        live.mkdir(parents=True, exist_ok=True)
        self.tokens = {name: secrets.token_urlsafe(18) for name in self.names}
        self.slots = {n: SampleSlot(self._tmp / f"{n}.sample", create=True) for n in self.names}
        self.views = {n: BlobSlot(self._tmp / f"{n}.view", create=True) for n in self.names}
        self._config_path = self._tmp / "server.json"
        missing = sorted(set(self.names) - set(passwords or {})) if tls else []
        if missing:
            raise ConsoleError(
                f"the secure profile has no console credential for {', '.join(missing)} "
                "(teleop certs --console-pilot NAME)"
            )
        body = {
            "names": list(tls_names),
            "host": cfg.host,
            "port": cfg.port,
            "max_rate_hz": cfg.max_rate_hz,
            "max_burst": cfg.max_burst,
            "max_message_bytes": cfg.max_message_bytes,
            "device_range_m": cfg.device_range_m,
            "tls": tls,
            "pilots": [
                {
                    "name": n,
                    "token": self.tokens[n],
                    "slot": str(self._tmp / f"{n}.sample"),
                    "view": str(self._tmp / f"{n}.view"),
                    "events": str(live / f"{n}.events.jsonl"),
                    "counts": str(live / f"{n}.counts.json"),
                    "hello": {"pilot": n, **hello[n]},
                    "password": (passwords or {}).get(n) if tls else None,
                }
                for n in self.names
            ],
        }
        fd = os.open(self._config_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # holds the tokens
        with os.fdopen(fd, "w") as f:
            json.dump(body, f)
        self.proc: subprocess.Popen | None = None
        self.urls: dict[str, str] = {}

    def start(self, timeout_s: float = START_TIMEOUT_S) -> dict[str, str]:
        """Start the server; return (and log) each pilot's URL once it listens."""
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "teleoperators.console.server", str(self._config_path)],
            stdout=subprocess.PIPE,
            stderr=None,
            text=True,
        )
        got: list[str] = []
        reader = threading.Thread(target=lambda: got.append(self.proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout_s)
        line = got[0] if got else ""
        if not line.startswith("console listening on "):
            self.close()
            raise ConsoleError(f"the console server did not start (port {self.cfg.port} in use?): {line!r}")
        base = line.split()[-1]
        for n in self.names:
            self.urls[n] = f"{base}/pilot/{n}?token={self.tokens[n]}"
            log.info("console for %s: %s", n, self.urls[n])
        fd = os.open(self.run_dir / "live" / "urls.json", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(self.urls, f)
        return self.urls

    def latest(self, name: str) -> SlotReading:
        return self.slots[name].read()

    def show(self, name: str, view: bytes) -> None:
        self.views[name].write(view)

    def counts(self) -> dict[str, dict]:
        out = {}
        for n in self.names:
            path = self.run_dir / "live" / f"{n}.counts.json"
            out[n] = json.loads(path.read_text()) if path.exists() else {}
        return out

    def close(self) -> None:
        """Stop the server (idempotent)."""
        if self._tmp is None:
            return
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for slot in (*self.slots.values(), *self.views.values()):
            slot.close()
        for f in self._tmp.iterdir():
            f.unlink()
        self._tmp.rmdir()
        self._tmp = None


PATH_POINTS = 240
"""Points of the task path drawn on the page (one period)."""


def pilot_hello(scenario, op: LiveOperator) -> dict:
    """What a page needs once: the task path to follow (if any), the safety workspace, where it starts."""
    from common.assembly import task_path

    s, task = scenario, task_path(scenario)
    path = None  # a free task ([task] target = false): nothing to follow
    if s.task.has_target:
        t = np.linspace(0.0, s.task.period_s, PATH_POINTS)
        path = np.round(task.position_m(t)[:, :2], 6).tolist()
    lo, hi = np.array(s.safety.workspace_min_m), np.array(s.safety.workspace_max_m)
    center = list(s.task.center_m[:2])
    half = max(1.6 * s.task.radius_m, 0.15)
    return {
        "path_m": path,
        "workspace_min_m": lo.tolist(),
        "workspace_max_m": hi.tolist(),
        "start_m": list(op.state.command_m),
        "view_center_m": center,
        "view_half_width_m": half,
        "scale": op.cfg.scale,
        "heartbeat_timeout_ms": op.cfg.heartbeat_timeout_s * 1e3,
    }


def start_console(
    station,
    scenario,
    run_dir: Path,
    *,
    port_offset: int = 0,
    port: int | None = None,
    secure_dir: str | Path | None = None,
):
    """The console of a station's live pilots (its `operators` that are `LiveOperator`s): started, with the
    feed its loop calls; (None, None) when it hosts none. `port`, else `TELEOP_CONSOLE_PORT`, else the
    scenario's port (+ `port_offset`). With the secure profile (`secure_dir`) it serves
    HTTPS with `DIR/console/`'s certificate and asks each pilot for its credential."""
    from common.assembly import task_path

    pilots = [op for op in station.operators if isinstance(op, LiveOperator) and op.source == "console"]
    if not pilots:
        return None, None
    c = scenario.console
    if port is None and os.environ.get("TELEOP_CONSOLE_PORT"):  # overrides [console] port (0: any free one)
        port = int(os.environ["TELEOP_CONSOLE_PORT"])
    chosen = port if port is not None else (c.port + port_offset if c.port else 0)
    cfg = ConsoleConfig(host=c.host, port=chosen)
    tls = passwords = None
    tls_names: tuple[str, ...] = ()
    if secure_dir is not None:
        from cryptography import x509

        from teleop.certs import console_files, read_console_pilots

        files = console_files(Path(secure_dir))
        if not files["pilots"].is_file():
            raise ConsoleError(
                f"{secure_dir} holds no console files: re-run `teleop certs --out {secure_dir}`"
            )
        tls = {"cert": str(files["cert"]), "key": str(files["key"])}
        passwords = read_console_pilots(files["pilots"])
        cert = x509.load_pem_x509_certificate(files["cert"].read_bytes())
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        tls_names = tuple(str(n.value) for n in san)
    hello = {op.name: pilot_hello(scenario, op) for op in pilots}
    driver = ConsoleDriver(pilots, cfg, run_dir, hello, tls=tls, passwords=passwords, tls_names=tls_names)
    driver.start()
    task = task_path(scenario)
    target = task.position_m if scenario.task.has_target else None
    feed = LiveFeed(station, pilots, driver, cfg.view_rate_hz, target=target)
    return driver, feed


class LiveFeed:
    """Around each step of a station that hosts live pilots (module docstring)."""

    def __init__(
        self, station, pilots: list[LiveOperator], driver: ConsoleDriver, view_rate_hz: float, target=None
    ) -> None:
        self.station = station
        self.pilots = pilots
        self.driver = driver
        self.target = target  # task time (s) → X_ref (3,), the path the pilot is asked to follow; or None
        self.view_period_ns = int(1e9 / view_rate_hz)
        self._next_view_ns = 0
        self._estops_seen = {p.name: 0 for p in pilots}
        self._encode = msgspec.json.Encoder().encode

    def close(self) -> dict:
        """Stop the console; what its pages sent, accepted and rejected by reason, per pilot."""
        self.driver.close()
        return {"console": {"urls_file": "live/urls.json", "pilots": self.driver.counts()}}

    def before_step(self, now_ns: int) -> None:
        for op in self.pilots:
            r = self.driver.latest(op.name)
            if r.seq >= 0 and r.connected:
                op.hand_over(Sample(r.seq, r.device_m, r.enable, r.clutch), (now_ns - r.recv_ns) * 1e-9)
            else:
                op.hand_over(None, -1.0)
            if r.estop_requests != self._estops_seen[op.name]:
                self._estops_seen[op.name] = r.estop_requests
                self.station.request_estop(r.estop_engage, f"console {op.name}")

    def after_step(self, now_ns: int) -> None:
        if now_ns < self._next_view_ns:
            return
        self._next_view_ns = now_ns + self.view_period_ns
        target = None
        if self.target is not None:
            target = self.target((now_ns - self.station.t0_ns) * 1e-9).tolist()
        for op in self.pilots:
            view = self.station.pilot_view(op, now_ns)
            view["target_m"] = target
            self.driver.show(op.name, self._encode(view))


class RecordedFeed:
    """Hands each tick the sample a recorded run's tick consumed (`<pilot>_sample` signals, by tick time)."""

    def __init__(self, pilots: list[LiveOperator], rows: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        self.pilots = pilots
        self.rows = {}
        for op in pilots:
            t_ns, values = rows[op.name]
            self.rows[op.name] = {int(t): v for t, v in zip(t_ns.tolist(), values, strict=True)}

    def before_step(self, now_ns: int) -> None:
        for op in self.pilots:
            row = self.rows[op.name].get(now_ns)
            if row is None:
                raise ValueError(f"the recording has no {op.name} sample at tick {now_ns}")
            op.hand_over(*row_sample(row))

    def after_step(self, now_ns: int) -> None:
        pass
