"""Safety logic of the slave: command freshness, authority fail-over, hold and re-acquisition. Pure code.

Anchors: MoveIt Servo (command timeout → smooth halt), ros2_controllers' joint trajectory controller (hold on
timeout), ISO 10218-1 (250 mm/s reduced speed).

Freshness is judged by the message's own timestamp *and* by its arrival, never by arrival alone:
- a command is **stale** when its age (now − its sample time; send_ns where it has none) exceeds
  `stale_after_s`. On our link every command is
  at least the link delay old, so a Servo-style 0.1 s threshold would hold forever; `stale_after_s` must
  exceed the link's delay plus jitter. It is an operator's setting (like a safety bound), not knowledge the
  control logic uses: `derive_stale_after_s` computes a value from *measured* message ages with a margin.
- the **watchdog** trips when no fresh command has been consumed for `watchdog_timeout_ms`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from common.numerics import vector_norm


class Authority(Enum):
    """Who drives the robot right now."""

    BLEND = "blend"  # masters and co-pilot, arbitrated (Eq. 13)
    MASTER_ONLY = "master_only"  # the co-pilot is gone or stale
    COPILOT_ONLY = "copilot_only"  # the masters are gone or stale, and the scenario allows a take-over
    HOLD = "hold"  # nobody fresh: decelerate and keep position
    ESTOP = "estop"  # latched emergency stop: hold until an explicit reset


@dataclass(frozen=True)
class SafetyLimits:
    """Configured limits, units in the names."""

    stale_after_s: float = 1.0  # a command older than this is not executed (must exceed delay + jitter)
    # No fresh command for this long → hold. On a lossy TCP-like link it must exceed one retransmission plus a
    # period, or every lost message trips it for a tick (load_scenario warns).
    watchdog_timeout_ms: float = 200.0
    copilot_takeover: bool = True  # masters gone → the co-pilot alone may drive
    max_ee_speed_m_s: float = 0.25  # reduced speed, ISO 10218-1
    hold_decel_m_s2: float = 2.0  # deceleration to standstill when holding
    max_ee_accel_m_s2: float = 2.5  # bound on the tool acceleration of speed-limited moves
    reacquire_speed_m_s: float = 0.05  # approach speed back onto the command after a hold
    max_force_n: float = 30.0  # contact force above which the tool stops pressing further

    def __post_init__(self) -> None:
        for name in (
            "stale_after_s",
            "watchdog_timeout_ms",
            "max_ee_speed_m_s",
            "hold_decel_m_s2",
            "max_ee_accel_m_s2",
            "reacquire_speed_m_s",
            "max_force_n",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a positive number, got {v!r}")


def derive_stale_after_s(measured_ages_s: np.ndarray, margin_s: float = 0.25, floor_s: float = 0.1) -> float:
    """A staleness threshold from *measured* message ages: their p99 plus a margin (never below `floor_s`)."""
    ages = np.asarray(measured_ages_s, dtype=np.float64)
    if ages.size == 0:
        raise ValueError("need at least one measured message age")
    return max(floor_s, float(np.percentile(ages, 99)) + margin_s)


class SourceMonitor:
    """Freshness of one command source (the masters' stream, or the co-pilot's)."""

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self.last_fresh_ns: int | None = None  # when the last fresh command was consumed
        self.last_stamp_ns: int | None = None  # sample (else send) time of the last fresh command
        self.present = True  # liveliness: is the station alive at all

    def consumed(self, stamp_ns: int, now_ns: int) -> bool:
        """A command consumed at `now_ns`, stamped `stamp_ns` (its sample time, else its send time); returns
        whether it is fresh (and so may be executed)."""
        age_s = (now_ns - stamp_ns) * 1e-9
        if age_s > self.limits.stale_after_s:
            return False
        # Keep the latest release: on a short udp link, an arrival fed late can be released earlier.
        last = self.last_fresh_ns
        self.last_fresh_ns = now_ns if last is None else max(last, now_ns)
        self.last_stamp_ns = stamp_ns
        return True

    def fresh(self, now_ns: int) -> bool:
        """Alive, a fresh command within the watchdog timeout, and the latest one not stale by now."""
        if not self.present or self.last_fresh_ns is None or self.last_stamp_ns is None:
            return False
        if (now_ns - self.last_fresh_ns) * 1e-6 > self.limits.watchdog_timeout_ms:
            return False
        return (now_ns - self.last_stamp_ns) * 1e-9 <= self.limits.stale_after_s


def choose_authority(
    master_fresh: bool, copilot_fresh: bool, *, copilot_enabled: bool, takeover: bool, estop: bool
) -> Authority:
    """Fail-over: both → blend; co-pilot gone → masters; masters gone → co-pilot if allowed; else hold."""
    if estop:
        return Authority.ESTOP
    if master_fresh and copilot_fresh and copilot_enabled:
        return Authority.BLEND
    if master_fresh:
        return Authority.MASTER_ONLY
    if copilot_fresh and copilot_enabled and takeover:
        return Authority.COPILOT_ONLY
    return Authority.HOLD


class MotionGovernor:
    """Turns the wanted Cartesian target into the one that is safe to send this tick.

    - running: the target, at most `max_ee_speed_m_s` away per second;
    - holding (hold or e-stop): decelerate at `hold_decel_m_s2` to zero velocity, then keep that position;
    - after a hold: re-acquire the command, starting at `reacquire_speed_m_s` and rising at the acceleration
      bound to at most that much faster than the command itself moves (no jump, and a moving command is
      caught up too), then run normally;
    - contact: while the measured normal force exceeds `max_force_n`, no further motion into the surface.
    """

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self.v_m_s = np.zeros(3)  # the governor's own commanded velocity
        self.x_m: np.ndarray | None = None  # last safe target
        self.reacquiring = False
        self._held_last_tick = False

    def reset(self, x_m: np.ndarray) -> None:
        self.x_m = np.asarray(x_m, dtype=np.float64).copy()
        self.v_m_s = np.zeros(3)
        self.reacquiring = False
        self._held_last_tick = False

    def step(
        self,
        x_wanted_m: np.ndarray | None,
        hold: bool,
        dt_s: float,
        force_n: np.ndarray | None = None,
        reacquire_after: bool = True,
        command_speed_m_s: float = 0.0,
    ) -> np.ndarray:
        """The safe target this tick. `reacquire_after=False` for an idle hold (nothing commanded yet):
        the first approach runs at the normal speed limit. `command_speed_m_s`: how fast the command itself
        moves (‖ẋ_sc‖). A re-acquisition's first tick is capped at `reacquire_speed_m_s`, later ticks at the
        command's speed plus that, because at a fixed cap below the command's speed the target would fall
        further behind and never catch up."""
        if self.x_m is None:
            raise RuntimeError("MotionGovernor.reset(x) first")
        lim = self.limits
        hold = hold or x_wanted_m is None
        first_after_hold, self._held_last_tick = self._held_last_tick, hold
        if hold:
            speed = vector_norm(self.v_m_s)
            new_speed = max(0.0, speed - lim.hold_decel_m_s2 * dt_s)
            self.v_m_s = self.v_m_s * (new_speed / speed) if speed > 0 else np.zeros(3)
            self.reacquiring = self.reacquiring or reacquire_after
        else:
            cap = lim.max_ee_speed_m_s
            if self.reacquiring and first_after_hold:  # a re-acquisition starts at the approach speed
                cap = lim.reacquire_speed_m_s
            elif self.reacquiring:  # and may then rise, at the acceleration bound, to catch up
                cs = float(command_speed_m_s)
                cs = min(max(cs, 0.0), cap) if math.isfinite(cs) else cap  # an untrusted field: bounded
                cap = min(cap, cs + lim.reacquire_speed_m_s)
            d = np.asarray(x_wanted_m, dtype=np.float64) - self.x_m
            dist = vector_norm(d)
            v = d / dt_s
            speed = dist / dt_s
            limited = speed > cap
            if limited:
                v = v * (cap / speed)
            if limited or self.reacquiring:
                # A speed-limited move (a long approach, a jump in the command) and every re-acquisition
                # tick also get a bounded acceleration, so a standing arm does not leap to speed (not even
                # onto a moving command a tick away) and does not overshoot the cap. Ordinary tracking
                # passes through untouched: the PID's small corrections stay immediate.
                dv = v - self.v_m_s
                dv_norm = vector_norm(dv)
                if dv_norm > lim.max_ee_accel_m_s2 * dt_s:
                    v = self.v_m_s + dv * (lim.max_ee_accel_m_s2 * dt_s / dv_norm)
                    limited = True
            if self.reacquiring and not limited:
                self.reacquiring = False  # caught up with the command: normal speed from now on
            self.v_m_s = v
        if force_n is not None and float(force_n[2]) > lim.max_force_n and self.v_m_s[2] < 0.0:
            self.v_m_s = self.v_m_s * np.array([1.0, 1.0, 0.0])  # do not press further
        self.x_m = self.x_m + self.v_m_s * dt_s
        return self.x_m.copy()


class EstopLatch:
    """Latched emergency stop: engaged by any station, released only by an explicit reset."""

    def __init__(self) -> None:
        self.engaged = False
        self.by: str | None = None
        self.reason = ""

    def update(self, engaged: bool, station: str, reason: str = "") -> None:
        if engaged:
            if not self.engaged:
                self.by, self.reason = station, reason
            self.engaged = True
        else:
            self.engaged, self.by, self.reason = False, None, ""
