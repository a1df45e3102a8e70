"""What a console page may send, checked before anything reaches the station (pure: no I/O, no clock).

A page sends JSON text frames:

    {"type": "sample", "seq": int, "t_ms": float, "x": float, "y": float, "z": float,
     "enable": bool, "drag": bool}          device position (m, the console's task-plane frame), ~50 Hz
                                            and on every pointer move; `drag` false = clutch open
    {"type": "estop", "engage": bool}       the stop button (true) or the explicit reset (false)

`t_ms` is the page's clock (performance.timeOrigin + now(), epoch ms), recorded for latency, never used for
control: the station judges a sample's age by the host's receive time. Each frame is checked in order:
size, rate, JSON, exact fields and types, finite numbers, range, increasing `seq`; the first failure is its
reason (`REASONS`), counted and never fused.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

REASONS = ("oversized", "too_fast", "malformed", "non_finite", "out_of_range", "out_of_order")

_SAMPLE_FIELDS = {"type", "seq", "t_ms", "x", "y", "z", "enable", "drag"}
_ESTOP_FIELDS = {"type", "engage"}


class Refused(ValueError):
    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class PageSample:
    seq: int
    t_ms: float
    device_m: tuple[float, float, float]
    enable: bool
    drag: bool


@dataclass(frozen=True)
class PageEstop:
    engage: bool


class TokenBucket:
    """At most `rate_hz` a second on average, `burst` at once; time comes from the caller."""

    def __init__(self, rate_hz: float, burst: int) -> None:
        self.rate_hz, self.burst = rate_hz, float(burst)
        self.tokens, self.t_s = float(burst), None

    def take(self, now_s: float) -> bool:
        if self.t_s is not None:
            self.tokens = min(self.burst, self.tokens + (now_s - self.t_s) * self.rate_hz)
        self.t_s = now_s
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def parse_frame(text: str, *, last_seq: int, max_bytes: int, range_m: float) -> PageSample | PageEstop:
    """One frame → a sample or an e-stop request; raises Refused(reason) (the rate is the caller's)."""
    if len(text) > max_bytes:  # characters ≥ bytes / 4: a cheap bound before encoding
        raise Refused("oversized", f"{len(text)} characters")
    if len(text.encode()) > max_bytes:
        raise Refused("oversized", f"more than {max_bytes} bytes")
    try:
        msg = json.loads(text)
    except (ValueError, RecursionError):
        raise Refused("malformed", "not JSON") from None
    if not isinstance(msg, dict):
        raise Refused("malformed", "not an object")
    kind = msg.get("type")
    if kind == "estop":
        if set(msg) != _ESTOP_FIELDS or not isinstance(msg["engage"], bool):
            raise Refused("malformed", "estop needs exactly type, engage (bool)")
        return PageEstop(msg["engage"])
    if kind != "sample" or set(msg) != _SAMPLE_FIELDS:
        raise Refused("malformed", f"fields {sorted(map(str, msg))[:8]}")
    seq, numbers = msg["seq"], (msg["t_ms"], msg["x"], msg["y"], msg["z"])
    if not isinstance(seq, int) or isinstance(seq, bool) or not all(map(_is_number, numbers)):
        raise Refused("malformed", "seq must be an integer, t_ms, x, y, z numbers")
    if not isinstance(msg["enable"], bool) or not isinstance(msg["drag"], bool):
        raise Refused("malformed", "enable and drag must be booleans")
    try:
        finite = all(math.isfinite(v) for v in numbers)
    except OverflowError:  # an integer too large for a float
        raise Refused("out_of_range", "a number beyond a float") from None
    if not finite:
        raise Refused("non_finite", "NaN or infinity")
    if max(abs(msg["x"]), abs(msg["y"]), abs(msg["z"])) > range_m or not 0 <= seq < 2**53:
        raise Refused("out_of_range", f"beyond {range_m} m, or seq outside [0, 2^53)")
    if seq <= last_seq:
        raise Refused("out_of_order", f"seq {seq} after {last_seq}")
    device = (float(msg["x"]), float(msg["y"]), float(msg["z"]))
    return PageSample(seq, float(msg["t_ms"]), device, msg["enable"], msg["drag"])
