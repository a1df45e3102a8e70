"""Master station logic: N operators → KF fusion X_mc (§II-A) → slave; slave state → X̂_s → force feedback.

Pure step code: `receive` takes a decoded message, `step` advances one control tick and hands messages to
a publish sink. No clocks, no sockets; `__main__` (wall clock, Zenoh) and the offline runner drive it.

Delay-free force feedback (§II-C, DESIGN.md §1). The slave's state reaches the master late, so the master
predicts the *current* slave state from what it commands itself: each received slave state gives the offset
δ = X_s(t_send) − X_mc(t_send) between where the slave was and what this station was commanding at the
instant the state was sent (looked up in its own command history; only measured timestamps are used, never
the configured delay). Every tick the master-side KF (Remark 1) filters X_mc(now) + δ into X̂_s, and the
fitted IT2 T–S estimator (common.force_estimator, loaded from `force_model_path`) turns X̂_s and the
scenario's surface into the rendered force F̂_se (normal component; the environment only pushes, so it is
clipped at 0). The delayed measured force is still recorded as `force_received`: the direct-reflection
baseline, and the rendered force with `force_source = "direct_reflection"`.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from common.force_estimator import MATERIAL_CODES, load_estimator, material_one_hot, state_features_one
from common.kalman import FusionKalman, make_preset
from common.messages import MasterCommand, Message, SlaveState
from common.operators import Deadman, Operator, deadmen_for, sample_operators
from common.pilot_view import EstopButton, hand_force, pilot_view
from common.provenance import sha256_file
from common.rerun_log import RunLog
from common.signals import SignalLog
from master_station.config import MasterConfig

Publish = Callable[[str, Message], None]
log = logging.getLogger(__name__)

COMMAND_HISTORY_TICKS = 2000
"""Own commands kept for the δ look-up (20 s at 100 Hz): a buffer size, not knowledge of the delay."""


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
        deadmen: Sequence[Deadman] | None = None,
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
        self.force_source = cfg.force_source
        self.estimator = None
        slave_preset = preset
        if cfg.force_source not in ("estimator", "direct_reflection"):
            raise ValueError(
                f"force_source must be 'estimator' or 'direct_reflection', got {cfg.force_source!r}"
            )
        if cfg.force_source == "estimator" and cfg.surface not in MATERIAL_CODES:
            log.info("surface %r: no contact to estimate, rendering direct reflection", cfg.surface)
            self.force_source = "direct_reflection"
        if self.force_source == "estimator":
            est = load_estimator(cfg.force_model_path)
            self.estimator = est.compile()
            self._material_code = material_one_hot(cfg.surface)
            # X̂_s must come from the filter the estimator was trained on.
            slave_preset = make_preset(est.meta.get("kalman_preset", cfg.kalman_preset), cfg.control_dt_s)
            models = self.signals.meta.setdefault("models", {})
            models[Path(cfg.force_model_path).name] = sha256_file(Path(cfg.force_model_path))
        # Master-side KF → X̂_s (Remark 1): over X_mc(now) + δ (estimator) or the delayed state itself.
        self.slave_kf = FusionKalman(slave_preset, n_obs=1, control_dt_s=cfg.control_dt_s)
        self.signals.meta["force_source"] = self.force_source
        self.seq = 0
        self.deadmen = deadmen_for(len(self.operators), deadmen, self.operators)
        self._operator_signals = [f"master_{k}" for k in range(1, len(self.operators) + 1)]
        # Live pilots (teleoperators.live.LiveOperator): each tick's consumed sample is recorded for replay.
        self._live = [
            (f"{name}_sample", op)
            for name, op in zip(self._operator_signals, self.operators, strict=False)
            if hasattr(op, "last_row")
        ]
        self.estop_button = EstopButton(cfg.station_id)  # a live pilot's stop and reset
        self._X_mc: np.ndarray | None = None  # the last tick's fusion and rendered force, for a pilot's view
        self._force_n = np.zeros(3)
        self._slave_present = True  # until liveliness says otherwise (offline runs have no liveliness)
        self._last_slave_ns: int | None = None
        self.latest_slave: SlaveState | None = None
        self._received_force_n: np.ndarray | None = None  # latest_slave.force_n as an array, made on receipt
        self._new_slave = False
        self._cmd_t_ns: deque[int] = deque(maxlen=COMMAND_HISTORY_TICKS)
        self._cmd_pos_m: deque[np.ndarray] = deque(maxlen=COMMAND_HISTORY_TICKS)
        self._offset_m: np.ndarray | None = None  # δ = X_s − X_mc at the slave state's sample time

    def receive(self, msg: Message, now_ns: int) -> None:
        """A slave state released by the backward link at `now_ns`."""
        if isinstance(msg, SlaveState):
            self.latest_slave = msg
            self._received_force_n = np.asarray(msg.force_n, dtype=np.float64)  # once, not every tick
            self._new_slave = True
            # Keep the latest release: on a short udp link, an arrival fed late can be released earlier.
            last = self._last_slave_ns
            self._last_slave_ns = now_ns if last is None else max(last, now_ns)
            self.signals.record("backward_delay_s", now_ns, (now_ns - msg.send_ns) * 1e-9)
            x_cmd = self._command_at(msg.sample_ns or msg.send_ns)  # δ at the state's own sample time
            if x_cmd is not None:
                self._offset_m = np.asarray(msg.ee_pos_m, dtype=np.float64) - x_cmd

    def _command_at(self, t_ns: int) -> np.ndarray | None:
        """The X_mc position this station was commanding at t_ns (zero-order hold; oldest if earlier)."""
        if not self._cmd_t_ns:
            return None
        k = bisect.bisect_right(self._cmd_t_ns, t_ns) - 1
        return self._cmd_pos_m[max(k, 0)]

    def _estimated_force(self, X_mc_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """F̂_se from the predicted current slave state, and that X̂_s (None before any slave state)."""
        if self._offset_m is None:
            return np.zeros(3), None
        X_s_hat = self.slave_kf.step((X_mc_pos + self._offset_m)[None, :])  # (3 axes, [x, ẋ, ẍ])
        x = state_features_one(X_s_hat, self._material_code)
        f_z = max(0.0, self.estimator(x))  # Eq. 21; contact only pushes
        return np.array([0.0, 0.0, f_z]), X_s_hat

    def presence(self, role: str, station_id: str, present: bool, now_ns: int) -> None:
        """Liveliness of the other stations: no slave → stop commanding (and render no force)."""
        if role == "slave":
            self._slave_present = present
            self.signals.record("slave_present", now_ns, float(present))

    @property
    def rendered_force_n(self) -> np.ndarray | None:
        """The force rendered at the last step (zero while the force stream is stale); None before it."""
        return self._force_n

    def request_estop(self, engaged: bool, reason: str) -> None:
        """A pilot pressed stop (or reset) on its console; `SlaveState.estop_engaged` confirms it."""
        self.estop_button.press(engaged, reason)

    def pilot_view(self, op, now_ns: int) -> dict:
        """What a live master pilot's console shows (`common.pilot_view`): the remote side only as the
        latest `SlaveState` this station's backward link released, so the pilot sees it as late as it is;
        the force bar as any device's hand gets it (`hand_force`: zero while the pilot is not engaged)."""
        return pilot_view(
            op,
            now_ns,
            self.t0_ns,
            self.latest_slave,
            self._last_slave_ns,
            self._X_mc,
            np.asarray(hand_force(self._force_n, op.engaged(0.0), math.inf)),  # the bar: force to the hand
            self._received_force_n,
        )

    def step(self, now_ns: int, publish: Publish) -> None:
        self.estop_button.send_due(publish, now_ns)
        t_s = (now_ns - self.t0_ns) * 1e-9
        z, engaged, z_used = sample_operators(self.operators, self.deadmen, t_s)  # (n_masters, 3)
        X_mc = self.fusion.step(z_used)  # Eq. 3–6, sequential scalar updates
        n_engaged = int(np.count_nonzero(engaged))  # as engaged.sum(), a quarter of its cost
        if n_engaged and self._slave_present:
            publish(
                "command",
                MasterCommand(
                    station=self.cfg.station_id,
                    epoch=self.epoch,
                    seq=self.seq,
                    send_ns=0,  # stamped by the transport at publish time
                    state_m=X_mc.tolist(),
                    n_operators=n_engaged,
                    sample_ns=now_ns,  # the tick the state belongs to (history restoration indexes by it)
                    operators_m=z.tolist(),  # each operator's own command beside their fusion (v4)
                    operators_engaged=[bool(e) for e in engaged],
                ),
            )
            self.seq += 1
        self.signals.record("engaged", now_ns, engaged)  # record stores float64
        self._cmd_t_ns.append(now_ns)
        self._cmd_pos_m.append(X_mc[:, 0].copy())

        force_n = np.zeros(3)
        received_n: np.ndarray | None = None
        if self.latest_slave is not None:
            # Direct reflection: the measured force as it arrives, delayed by the backward link. It is the
            # baseline the sensorless estimator must beat, and stays selectable.
            received_n = self._received_force_n
            self.signals.record("force_received", now_ns, received_n)
        if self.estimator is not None:
            force_n, X_s_hat = self._estimated_force(X_mc[:, 0])
            if X_s_hat is not None:
                self.signals.record("slave_estimate", now_ns, X_s_hat[:, 0])
                self.signals.record("force_estimated", now_ns, force_n)
        elif self.latest_slave is not None:
            obs = np.asarray(self.latest_slave.ee_pos_m)[None, :]
            if not self._new_slave:
                obs = np.full_like(obs, np.nan)  # predict only
            X_s_hat = self.slave_kf.step(obs)
            self.signals.record("slave_estimate", now_ns, X_s_hat[:, 0])
            force_n = received_n
        self._new_slave = False
        stream_age_ms = None if self._last_slave_ns is None else (now_ns - self._last_slave_ns) * 1e-6
        if (
            not self._slave_present
            or stream_age_ms is None
            or stream_age_ms > self.cfg.force_stream_timeout_ms
        ):
            force_n = np.zeros(3)  # the force stream stopped: render nothing, never the last value
        self.signals.record("force_rendered", now_ns, force_n)
        self._X_mc, self._force_n = X_mc, force_n
        for name, op in self._live:
            self.signals.record(name, now_ns, op.last_row)

        for name, zk in zip(self._operator_signals, z, strict=True):
            self.signals.record(name, now_ns, zk)
        self.signals.record("master_fused", now_ns, X_mc)
        if self.viz is not None and self.viz.due(now_ns):
            self.viz.set_time_ns(now_ns)
            for k, zk in enumerate(z, start=1):
                self.viz.log_position(f"master_{k}", zk)
            self.viz.log_position("master_fused", X_mc[:, 0])
            self.viz.log_vector("force/rendered", force_n, ("x", "y", "z"))
            if received_n is not None:
                self.viz.log_vector("force/received", received_n, ("x", "y", "z"))
