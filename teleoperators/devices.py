"""Device pilots beside a station: readers that hand the latest sample over, and force to the hand.

A device reader (`teleoperators/<device>/driver.py`) polls its device on its own thread and keeps only the
latest reading: the `Sample` its pure mapping made (`teleoperators/<device>/config.py`), when it was read,
how many e-stop presses it has seen, and whether the device is there at all. `DeviceFeed` is what the
station's loop calls around each step, as the console's `LiveFeed`:

- before the step it hands every device pilot its latest sample with the sample's age on the host clock
  (`LiveOperator.hand_over`; unplugged or silent for more than `HEARTBEAT_TIMEOUT_S` = released) and
  passes new e-stop presses to the station (`request_estop`);
- after the step it sends each pilot with a force channel the force its station rendered, through
  `hand_force`: clamped to the device's maximum, and zero when the pilot is not engaged or the station
  renders nothing (its force stream went stale).

The readers are the only code here that touches a device; the mappings and `hand_force` are pure, so a
recorded run (`<pilot>_sample`, per tick) replays offline through the same `LiveOperator` bit for bit.
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from dataclasses import dataclass

from common.pilot_view import hand_force
from teleoperators.live import LiveOperator, Sample

__all__ = ["DeviceError", "DeviceFeed", "Feeds", "Reading", "ThreadedReader", "hand_force", "start_devices"]

log = logging.getLogger(__name__)

EXTRAS = {  # source → (module it needs, the extra that installs it)
    "gamepad": ("pygame", "devices"),
    "keyboard": ("pynput", "devices"),
    "spacemouse": ("pyspacemouse", "devices"),
    "omega": ("forcedimension_core", "omega"),
}


class DeviceError(RuntimeError):
    """A device source cannot start: a missing extra, no such device. One line."""


def require(source: str):
    """Import the module a device source needs; DeviceError naming the extra if it is missing."""
    module, extra = EXTRAS[source]
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        hint = (
            "pip install forcedimension-core --no-deps, and Force Dimension's SDK (not its numpy extra)"
            if extra == "omega"
            else f'pip install -e ".[{extra}]"'
        )
        raise DeviceError(f"source {source!r} needs the {module} package: {hint} ({exc})") from None


@dataclass(frozen=True)
class Reading:
    """The latest state of one device, as its reader left it."""

    sample: Sample | None
    recv_ns: int  # host clock (time.time_ns) when `sample` was read; 0 without a sample
    estop_presses: int  # e-stop button presses seen so far
    connected: bool


class ThreadedReader:
    """Polls a device on a daemon thread every `poll_s`; subclasses implement `open`, `poll` and, with a
    force channel, `send_force` and `max_force_n`. Every device call happens on that thread (SDL and HID
    want one), so `render_force` only leaves the force for the thread to send."""

    name = "device"
    max_force_n = 0.0  # 0: no force channel
    poll_s = 0.002

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._reading = Reading(None, 0, 0, False)
        self._force: tuple[float, float, float] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0
        self._estops = 0
        self._estop_down = False
        self.error: str | None = None

    # --- on the device thread
    def open(self) -> None:  # pragma: no cover - per device
        raise NotImplementedError

    def poll(self) -> tuple[Sample | None, bool, bool]:  # pragma: no cover - per device
        """(sample or None if nothing new, e-stop button down, device connected)."""
        raise NotImplementedError

    def send_force(self, force_n: tuple[float, float, float]) -> None:
        return None

    def shutdown(self) -> None:
        return None

    def _run(self) -> None:
        try:
            self.open()
            while not self._stop.is_set():
                sample, estop_down, connected = self.poll()
                with self._lock:
                    if estop_down and not self._estop_down:
                        self._estops += 1
                    self._estop_down = estop_down
                    r = self._reading
                    if sample is not None:
                        r = Reading(sample, time.time_ns(), self._estops, connected)
                    else:
                        r = Reading(r.sample if connected else None, r.recv_ns, self._estops, connected)
                    self._reading = r
                    force, self._force = self._force, None
                if force is not None:
                    self.send_force(force)
                self._stop.wait(self.poll_s)
        except Exception as exc:  # the pilot is released (no fresh samples); the station keeps running
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("%s reader stopped: %s", self.name, self.error)
            with self._lock:
                self._reading = Reading(None, 0, self._estops, False)
        finally:
            try:
                self.send_force((0.0, 0.0, 0.0))
            finally:
                self.shutdown()

    def next_seq(self) -> int:
        self._seq += 1
        return self._seq

    # --- on the station's thread
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"reader-{self.name}", daemon=True)
        self._thread.start()

    def latest(self) -> Reading:
        with self._lock:
            return self._reading

    def render_force(self, force_n: tuple[float, float, float]) -> None:
        with self._lock:
            self._force = force_n

    def close(self) -> dict:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        return {"estop_presses": self._estops, "error": self.error}


def make_reader(op: LiveOperator, cfg):
    """The reader for live pilot `op` whose scenario entry is `cfg` (common.scenario.OperatorConfig)."""
    source = cfg.kind
    if source == "gamepad":
        from teleoperators.gamepad.driver import GamepadReader

        return GamepadReader(op.name, cfg)
    if source == "keyboard":
        from teleoperators.keyboard.driver import KeyboardReader

        return KeyboardReader(op.name, cfg)
    if source == "spacemouse":
        from teleoperators.spacemouse.driver import SpaceMouseReader

        return SpaceMouseReader(op.name, cfg)
    if source == "haptic_sim":
        from teleoperators.haptic.driver import HapticReader, SimulatedHaptic

        return HapticReader(op.name, cfg, SimulatedHaptic())
    if source == "omega":
        from teleoperators.haptic.driver import HapticReader
        from teleoperators.omega.driver import OmegaDevice

        return HapticReader(op.name, cfg, OmegaDevice())
    raise DeviceError(f"no device reader for source {source!r}")


class DeviceFeed:
    """Around each step of a station with device pilots (module docstring)."""

    def __init__(self, station, pilots: list[LiveOperator], readers: dict, max_force_n: dict) -> None:
        self.station = station
        self.pilots = pilots
        self.readers = readers
        self.max_force_n = max_force_n
        self._estops = {op.name: 0 for op in pilots}

    def before_step(self, now_ns: int) -> None:
        for op in self.pilots:
            r = self.readers[op.name].latest()
            if r.sample is not None and r.connected:
                op.hand_over(r.sample, (now_ns - r.recv_ns) * 1e-9)
            else:
                op.hand_over(None, -1.0)
            if r.estop_presses != self._estops[op.name]:
                self._estops[op.name] = r.estop_presses
                self.station.request_estop(True, f"{op.source} {op.name}")

    def after_step(self, now_ns: int) -> None:
        rendered = getattr(self.station, "rendered_force_n", None)
        for op in self.pilots:
            limit = self.max_force_n[op.name]
            if limit <= 0.0:
                continue
            f = hand_force(rendered if rendered is not None else (0.0, 0.0, 0.0), op.engaged(0.0), limit)
            self.readers[op.name].render_force(f)
            self.station.signals.record(f"{op.name}_force", now_ns, f)

    def close(self) -> dict:
        return {"devices": {name: r.close() for name, r in self.readers.items()}}


def start_devices(station, scenario, configs: list) -> DeviceFeed | None:
    """Readers for the station's device pilots (`configs`: their scenario entries, in operator order),
    started; the feed its loop calls, or None when it hosts none."""
    pairs = [
        (op, cfg)
        for op, cfg in zip(station.operators, configs, strict=True)
        if isinstance(op, LiveOperator) and op.source != "console"
    ]
    if not pairs:
        return None
    pilots = [op for op, _ in pairs]
    readers, limits = {}, {}
    for op, cfg in pairs:
        reader = make_reader(op, cfg)
        limits[op.name] = min(cfg.max_force_n or reader.max_force_n, reader.max_force_n)
        reader.start()
        readers[op.name] = reader
        log.info(
            "%s: %s reader started (force to the hand up to %.1f N)", op.name, op.source, limits[op.name]
        )
    return DeviceFeed(station, pilots, readers, limits)


class Feeds:
    """Several feeds (the console's, the devices') called in order as one."""

    def __init__(self, *feeds) -> None:
        self.feeds = [f for f in feeds if f is not None]

    def before_step(self, now_ns: int) -> None:
        for f in self.feeds:
            f.before_step(now_ns)

    def after_step(self, now_ns: int) -> None:
        for f in self.feeds:
            f.after_step(now_ns)

    def close(self) -> dict:
        out: dict = {}
        for f in self.feeds:
            out |= f.close()
        return out
