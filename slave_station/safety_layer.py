"""The slave's safety layer: which commands may be executed, who has authority, and what target is safe.

Built from the pure pieces in `common.safety`; the slave station feeds it every consumed message, every
liveliness change and every tick, and takes from it the authority (blend, master only, co-pilot only,
hold, e-stop) and the safe Cartesian target.
"""

from __future__ import annotations

import logging

import numpy as np

from common.messages import CopilotCommand, EmergencyStop, MasterCommand
from common.safety import Authority, EstopLatch, MotionGovernor, SafetyLimits, SourceMonitor, choose_authority
from common.signals import SignalLog

log = logging.getLogger(__name__)

AUTHORITY_CODES = {a: k for k, a in enumerate(Authority)}
"""Authority as a number for the signal log: blend 0, master_only 1, copilot_only 2, hold 3, estop 4."""


class SlaveSafety:
    def __init__(
        self, limits: SafetyLimits, *, copilot_enabled: bool, home_m: np.ndarray, signals: SignalLog
    ):
        self.limits = limits
        self.copilot_enabled = copilot_enabled
        self.signals = signals
        self.master = SourceMonitor(limits)
        self.copilot = SourceMonitor(limits)
        self.estop = EstopLatch()
        self.governor = MotionGovernor(limits)
        self.governor.reset(home_m)
        self.authority = Authority.HOLD
        self._ever_commanded = False

    # ------------------------------------------------------------ inputs

    def accept(self, msg, now_ns: int) -> bool:
        """A consumed message: True when it may be used (fresh by its own timestamp)."""
        if isinstance(msg, EmergencyStop):
            was = self.estop.engaged
            self.estop.update(msg.engaged, msg.station, msg.reason)
            if self.estop.engaged != was:
                log.warning(
                    "emergency stop %s by %s %s",
                    "ENGAGED" if msg.engaged else "reset",
                    msg.station,
                    msg.reason,
                )
            return True
        monitor = self.master if isinstance(msg, MasterCommand) else self.copilot
        if not isinstance(msg, MasterCommand | CopilotCommand):
            return True
        # a master command is as old as its sample (the tick it belongs to); a co-pilot command as its send
        if monitor.consumed(getattr(msg, "sample_ns", 0) or msg.send_ns, now_ns):
            return True
        self.signals.reject("stale")
        return False

    def presence(self, role: str, present: bool) -> None:
        if role == "master":
            self.master.present = present
        elif role == "copilot":
            self.copilot.present = present

    # ------------------------------------------------------------ per tick

    def decide(self, now_ns: int) -> Authority:
        m, c = self.master.fresh(now_ns), self.copilot.fresh(now_ns)
        self._ever_commanded |= m
        auth = choose_authority(
            m,
            c and self._ever_commanded,  # the co-pilot alone never starts a run: the masters do
            copilot_enabled=self.copilot_enabled,
            takeover=self.limits.copilot_takeover,
            estop=self.estop.engaged,
        )
        if auth != self.authority:
            log.info("authority %s → %s", self.authority.value, auth.value)
            self.authority = auth
        self.signals.record("authority", now_ns, float(AUTHORITY_CODES[auth]))
        return auth

    def safe_target(
        self,
        x_wanted_m: np.ndarray | None,
        hold: bool,
        dt_s: float,
        force_n,
        command_speed_m_s: float = 0.0,
    ) -> np.ndarray:
        """Holding before anything was ever commanded is idle, not a fault: no slow re-acquisition after.
        `command_speed_m_s`: ‖ẋ_sc‖ of the final command (a re-acquisition catches up with it)."""
        return self.governor.step(
            x_wanted_m,
            hold,
            dt_s,
            np.asarray(force_n),
            reacquire_after=self._ever_commanded,
            command_speed_m_s=command_speed_m_s,
        )
