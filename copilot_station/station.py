"""Co-pilot station logic: the co-pilot's commands through its KF → X_cpf, Ẋ_cpf (Remark 1), to the slave."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from common.kalman import FusionKalman, make_preset
from common.messages import CopilotCommand, Message, SlaveState
from common.operators import Deadman, Operator, deadmen_for, sample_operators
from common.pilot_view import EstopButton, pilot_view
from common.rerun_log import RunLog
from common.signals import SignalLog
from copilot_station.config import CopilotConfig

Publish = Callable[[str, Message], None]


class CopilotStation:
    """The co-pilot(s) beside the slave robot; several are fused by one filter, as the masters are."""

    role = "copilot"

    def __init__(
        self,
        cfg: CopilotConfig,
        operators: Sequence[Operator],
        *,
        t0_ns: int,
        epoch: int,
        signals: SignalLog,
        viz: RunLog | None = None,
        deadmen: Sequence[Deadman] | None = None,
    ) -> None:
        self.cfg = cfg
        if not operators:
            raise ValueError("at least one co-pilot operator is needed")
        self.operators = list(operators)
        self.t0_ns = t0_ns
        self.epoch = epoch
        self.signals = signals
        self.viz = viz
        preset = make_preset(cfg.kalman_preset, cfg.control_dt_s)
        self.kf = FusionKalman(preset, len(self.operators), cfg.control_dt_s)
        self.seq = 0
        self.deadmen = deadmen_for(len(self.operators), deadmen, self.operators)
        self._operator_signals = [f"copilot_{k}" for k in range(1, len(self.operators) + 1)]
        self._slave_present = True  # until liveliness says otherwise
        self._live = [
            (f"{name}_sample", op)
            for name, op in zip(self._operator_signals, self.operators, strict=True)
            if hasattr(op, "last_row")
        ]
        self.latest_slave: SlaveState | None = None
        self._last_slave_ns: int | None = None
        self.estop_button = EstopButton(cfg.station_id)  # a live pilot's stop and reset
        self._X_cpf: np.ndarray | None = None

    def receive(self, msg: Message, now_ns: int) -> None:
        """Nothing the co-pilot station hears changes its commands (the e-stop is the slave's to act on); a
        slave state (heard only with a live co-pilot, over the LAN) is kept for the pilot's view."""
        if isinstance(msg, SlaveState):
            self.latest_slave, self._last_slave_ns = msg, now_ns

    def request_estop(self, engaged: bool, reason: str) -> None:
        """A pilot pressed stop (or reset) on its console; `SlaveState.estop_engaged` confirms it."""
        self.estop_button.press(engaged, reason)

    def pilot_view(self, op, now_ns: int) -> dict:
        """What a live co-pilot's console shows: the slave beside it as its LAN delivered it (undelayed)."""
        return pilot_view(
            op, now_ns, self.t0_ns, self.latest_slave, self._last_slave_ns, self._X_cpf, None, None
        )

    def presence(self, role: str, station_id: str, present: bool, now_ns: int) -> None:
        """Liveliness of the other stations: no slave → stop commanding."""
        if role == "slave":
            self._slave_present = present
            self.signals.record("slave_present", now_ns, float(present))

    def step(self, now_ns: int, publish: Publish) -> None:
        self.estop_button.send_due(publish, now_ns)
        t_s = (now_ns - self.t0_ns) * 1e-9
        z, engaged, z_used = sample_operators(self.operators, self.deadmen, t_s)  # (n_copilots, 3)
        X_cpf = self.kf.step(z_used)  # Remark 1: the co-pilot side KF
        if np.count_nonzero(engaged) and self._slave_present:  # engaged.any(), a third of its cost
            publish(
                "command",
                CopilotCommand(
                    station=self.cfg.station_id,
                    epoch=self.epoch,
                    seq=self.seq,
                    send_ns=0,
                    state_m=X_cpf.tolist(),
                ),
            )
            self.seq += 1
        for name, zk in zip(self._operator_signals, z, strict=True):
            self.signals.record(name, now_ns, zk)
        self.signals.record("copilot_filtered", now_ns, X_cpf)
        self._X_cpf = X_cpf
        for name, op in self._live:
            self.signals.record(name, now_ns, op.last_row)
        if self.viz is not None and self.viz.due(now_ns):
            self.viz.set_time_ns(now_ns)
            for k, zk in enumerate(z, start=1):
                self.viz.log_position(f"copilot_{k}", zk)
            self.viz.log_position("copilot_filtered", X_cpf[:, 0])
