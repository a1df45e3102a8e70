"""Master station logic: N operators → KF fusion X_mc (§II-A) → slave; slave state → X̂_s → force feedback.

Pure step code: `receive` takes a decoded message, `step` advances one control tick and hands messages to
a publish sink. No clocks, no sockets; `__main__` (wall clock, Zenoh) and the offline runner drive it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from common.kalman import FusionKalman, make_preset
from common.messages import MasterCommand, Message, SlaveState
from common.operators import Operator
from common.rerun_log import RunLog
from common.signals import SignalLog
from master_station.config import MasterConfig

Publish = Callable[[str, Message], None]


class MasterStation:
    """Two (or N) master operators with visual feedback, fused by one Kalman filter."""

    role = "master"

    def __init__(
        self,
        cfg: MasterConfig,
        operators: Sequence[Operator],
        *,
        t0_ns: int,
        epoch: int,
        signals: SignalLog,
        viz: RunLog | None = None,
    ) -> None:
        if len(operators) != cfg.n_masters:
            raise ValueError(f"{len(operators)} operators given, config expects {cfg.n_masters}")
        self.cfg = cfg
        self.operators = list(operators)
        self.t0_ns = t0_ns
        self.epoch = epoch
        self.signals = signals
        self.viz = viz
        preset = make_preset(cfg.kalman_preset, cfg.control_dt_s)
        self.fusion = FusionKalman(preset, n_obs=cfg.n_masters, control_dt_s=cfg.control_dt_s)
        # Master-side KF on the received (delayed) slave state: X̂_s (Remark 1).
        self.slave_kf = FusionKalman(preset, n_obs=1, control_dt_s=cfg.control_dt_s)
        self.signals.meta["force_source"] = cfg.force_source
        self.seq = 0
        self.latest_slave: SlaveState | None = None
        self._new_slave = False

    def receive(self, msg: Message, now_ns: int) -> None:
        """A slave state released by the backward link at `now_ns`."""
        if isinstance(msg, SlaveState):
            self.latest_slave = msg
            self._new_slave = True
            self.signals.record("backward_delay_s", now_ns, (now_ns - msg.send_ns) * 1e-9)

    def step(self, now_ns: int, publish: Publish) -> None:
        t_s = (now_ns - self.t0_ns) * 1e-9
        z = np.stack([op.position_m(t_s) for op in self.operators])  # (n_masters, 3)
        X_mc = self.fusion.step(z)  # Eq. 3–6, sequential scalar updates
        publish(
            "command",
            MasterCommand(
                station=self.cfg.station_id,
                epoch=self.epoch,
                seq=self.seq,
                send_ns=0,  # stamped by the transport at publish time
                state_m=X_mc.tolist(),
                n_operators=len(self.operators),
            ),
        )
        self.seq += 1

        force_n = np.zeros(3)
        if self.latest_slave is not None:
            obs = np.asarray(self.latest_slave.ee_pos_m)[None, :]
            if not self._new_slave:
                obs = np.full_like(obs, np.nan)  # predict only
            X_s_hat = self.slave_kf.step(obs)
            self._new_slave = False
            # Direct reflection: the measured force as it arrives, delayed by the backward link. It is the
            # baseline the sensorless estimator must beat, and stays selectable afterwards.
            force_n = np.asarray(self.latest_slave.force_n, dtype=np.float64)
            self.signals.record("slave_estimate", now_ns, X_s_hat[:, 0])
            self.signals.record("force_received", now_ns, force_n)
        self.signals.record("force_rendered", now_ns, force_n)

        for k, zk in enumerate(z, start=1):
            self.signals.record(f"master_{k}", now_ns, zk)
        self.signals.record("master_fused", now_ns, X_mc)
        if self.viz is not None:
            self.viz.set_time_ns(now_ns)
            for k, zk in enumerate(z, start=1):
                self.viz.log_position(f"master_{k}", zk)
            self.viz.log_position("master_fused", X_mc[:, 0])
            self.viz.log_vector("force/rendered", force_n, ("x", "y", "z"))
