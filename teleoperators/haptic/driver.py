"""The haptic reader (any `HapticDevice` on the reader thread) and the simulated device."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

from teleoperators.devices import ThreadedReader
from teleoperators.haptic.config import SIM_MAX_FORCE_N, handle_position
from teleoperators.live import Sample


class HapticDevice(Protocol):
    max_force_n: float

    def open(self) -> None: ...
    def read(self) -> tuple[tuple[float, float, float], tuple[bool, ...]]: ...
    def render_force(self, force_n: tuple[float, float, float]) -> None: ...
    def close(self) -> None: ...


def circling_hand(t_s: float) -> tuple[float, float, float]:
    """The simulated hand's default: a 3 cm circle in the horizontal plane every 8 s, from rest."""
    import math

    w = 2.0 * math.pi / 8.0
    ramp = min(1.0, t_s / 2.0)  # eases in over 2 s
    return (0.03 * ramp * math.sin(w * t_s), 0.03 * ramp * (math.cos(w * t_s) - 1.0), 0.0)


class SimulatedHaptic:
    """A handle held by a compliant simulated hand (teleoperators/haptic/config.py). Thread-safe: a test
    moves the hand (`hand_m`, `deadman`) while the reader reads it."""

    max_force_n = SIM_MAX_FORCE_N

    def __init__(self, hand_m: Callable[[float], tuple[float, float, float]] | None = None) -> None:
        self.hand_m = hand_m or circling_hand
        self.deadman = True
        self.clutch = False
        self.forces: list[tuple[int, tuple[float, float, float]]] = []  # (time.time_ns, force) received
        self._force = (0.0, 0.0, 0.0)
        self._t0 = time.monotonic()
        self._lock = threading.Lock()

    def open(self) -> None:
        self._t0 = time.monotonic()

    def read(self):
        with self._lock:
            hand = self.hand_m(time.monotonic() - self._t0)
            return handle_position(hand, self._force), (self.deadman, self.clutch)

    def render_force(self, force_n) -> None:
        f = tuple(float(v) for v in force_n)
        with self._lock:
            self._force = f
            self.forces.append((time.time_ns(), f))

    def received(self) -> list[tuple[int, tuple[float, float, float]]]:
        with self._lock:
            return list(self.forces)

    def close(self) -> None:
        return None


class HapticReader(ThreadedReader):
    """A `HapticDevice` as a live pilot: position (device metres) and its two buttons; forces sent back."""

    poll_s = 0.001

    def __init__(self, name: str, scenario_cfg, device: HapticDevice) -> None:
        super().__init__()
        self.name = name
        self.device = device
        self.max_force_n = device.max_force_n

    def open(self) -> None:
        self.device.open()

    def poll(self):
        pos, buttons = self.device.read()
        enable = bool(buttons[0]) if buttons else False
        clutch = bool(buttons[1]) if len(buttons) > 1 else False
        return Sample(self.next_seq(), tuple(float(v) for v in pos), enable, clutch), False, True

    def send_force(self, force_n) -> None:
        self.device.render_force(force_n)

    def shutdown(self) -> None:
        self.device.close()
