"""Slave station logic: restore X_d → X_mf, arbitrate with X_cpf (Eq. 13) → X_sc, PID + IK on the iiwa.

Pure step code around an injected robot (the PyBullet iiwa, or any object with the same methods).
Restoration and arbitration are pluggable strategies chosen in the scenario.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.control import (
    Arbitration,
    ArbitrationInput,
    CartesianPid,
    Restoration,
    blend,
    clip_to_box,
)
from common.messages import CopilotCommand, MasterCommand, Message, SlaveState, state_array
from common.numerics import clip, vector_norm
from common.provenance import sha256_file
from common.rerun_log import RunLog
from common.safety import Authority
from common.signals import SignalLog
from common.task import TaskPath
from slave_station.config import SlaveConfig
from slave_station.safety_layer import AUTHORITY_CODES, SlaveSafety

Publish = Callable[[str, Message], None]


class SlaveStation:
    role = "slave"

    def __init__(
        self,
        cfg: SlaveConfig,
        robot,  # slave_station.robot.IiwaSim or a stand-in with reset/command/step
        restoration: Restoration,
        arbitration: Arbitration,
        *,
        task: TaskPath | None,  # the known task target (paper's premise), None when unknown
        t0_ns: int,
        epoch: int,
        signals: SignalLog,
        viz: RunLog | None = None,
    ) -> None:
        self.cfg = cfg
        self.robot = robot
        self.restoration = restoration
        self.arbitration = arbitration
        self.task = task
        self.t0_ns = t0_ns
        self.epoch = epoch
        self.signals = signals
        self.viz = viz
        self.pid = CartesianPid(cfg.pid)
        self._box_lo_m = np.asarray(cfg.workspace_min_m, dtype=np.float64)  # once, not twice a tick
        self._box_hi_m = np.asarray(cfg.workspace_max_m, dtype=np.float64)
        self.seq = 0
        self.robot_state = robot.reset()
        self.home_m = np.asarray(self.robot_state.ee_pos_m, dtype=np.float64).copy()
        self.latest_master: MasterCommand | None = None
        self.latest_copilot: CopilotCommand | None = None
        self.safety = SlaveSafety(
            cfg.safety, copilot_enabled=cfg.copilot_enabled, home_m=self.home_m, signals=signals
        )
        self._held = True  # holding (before the first command, or after a fault): the PID restarts after
        self._X_mf: np.ndarray | None = None  # last restored master state, for logging
        self._X_cpf: np.ndarray | None = None
        self._forward_delay_s: float | None = None  # of the master command in use, reported in SlaveState
        urdf = Path(robot.urdf_path)
        signals.meta["models"] = {urdf.name: sha256_file(urdf)}
        for strategy in (restoration, arbitration):  # learned strategies: the model file they loaded
            path = getattr(strategy, "model_path", None)
            if path:
                signals.meta["models"][Path(path).name] = sha256_file(Path(path))
        if viz is not None:
            viz.log_robot_urdf(robot.urdf_path, robot.JOINT_NAMES)

    def receive(self, msg: Message, now_ns: int) -> None:
        """A message released by the link at `now_ns` (forward link for masters, LAN for the co-pilot).

        Delays are recorded for every command consumed; only fresh ones (by their own timestamp) are used.
        """
        if isinstance(msg, MasterCommand):
            delay_s = (now_ns - msg.send_ns) * 1e-9
            self.signals.record("forward_delay_s", now_ns, delay_s)
            # its age by its sample time, which freshness judges (send_ns − sample_ns is the publish lag)
            self.signals.record(
                "forward_sample_age_s", now_ns, (now_ns - (msg.sample_ns or msg.send_ns)) * 1e-9
            )
            if self.safety.accept(msg, now_ns):
                self.latest_master = msg
                self._forward_delay_s = delay_s
                self.restoration.observe(msg)  # history strategies keep it
        elif isinstance(msg, CopilotCommand):
            self.signals.record("copilot_delay_s", now_ns, (now_ns - msg.send_ns) * 1e-9)
            if self.safety.accept(msg, now_ns):
                self.latest_copilot = msg
        else:  # the emergency stop: when it arrived (no link delay), and if it engages (1) or resets (0)
            self.signals.record("estop_received", now_ns, float(msg.engaged))
            self.safety.accept(msg, now_ns)

    def _engaged_pilots(self, now_ns: int) -> list[str]:
        """The pilots whose commands are fresh now: each engaged master operator (`master/<k>`, from the
        latest master command) and the co-pilot station."""
        out = []
        m = self.latest_master
        if m is not None and self.safety.master.fresh(now_ns):
            out += [f"{m.station}/{k}" for k, e in enumerate(m.operators_engaged, start=1) if e]
        c = self.latest_copilot
        if c is not None and self.safety.copilot.fresh(now_ns):
            out.append(c.station)
        return out

    def presence(self, role: str, station_id: str, present: bool, now_ns: int) -> None:
        """Liveliness of the other stations (authority fail-over)."""
        self.safety.presence(role, present)
        self.signals.record(f"{role}_present", now_ns, float(present))

    def _final_command(self, now_ns: int) -> tuple[np.ndarray | None, np.ndarray]:
        """X_sc and the applied W_m diagonal, as the current authority allows; None = hold."""
        dt = self.cfg.control_dt_s
        authority = self.safety.decide(now_ns)
        if authority in (Authority.HOLD, Authority.ESTOP):
            return None, np.zeros(3)
        if authority == Authority.COPILOT_ONLY:  # the masters are gone: the co-pilot drives alone
            X_cpf = state_array(self.latest_copilot)
            self._X_cpf = X_cpf
            self.signals.record("copilot_received", now_ns, X_cpf)
            return X_cpf, np.ones(3)
        X_d = state_array(self.latest_master)
        age_s = (now_ns - self.latest_master.send_ns) * 1e-9  # measured message age
        X_mf = self.restoration.restore(X_d, age_s)
        self.signals.record("delayed", now_ns, X_d)
        self.signals.record("delayed_age_s", now_ns, age_s)
        self.signals.record("restored", now_ns, X_mf)
        used = getattr(self.restoration, "using_history", None)
        if used is not None:  # history strategies: 1 = the predictor ran, 0 = its fallback (start, gap, jump)
            self.signals.record("restoration_history_used", now_ns, float(used))
        weights = getattr(self.restoration, "weights", None)
        if weights is not None:  # scored_blend: each predictor's weight and the switch part of the move
            self.signals.record("restoration_weights", now_ns, weights)
            self.signals.record("restoration_switch_m", now_ns, self.restoration.last_switch_m)
        self._X_mf = X_mf
        if authority == Authority.MASTER_ONLY or self.latest_copilot is None:
            return X_mf, np.zeros(3)
        X_cpf = state_array(self.latest_copilot)
        x_ref = None
        if self.task is not None:
            x_ref = self.task.position_m((now_ns - self.t0_ns) * 1e-9)
        m = self.latest_master
        engaged = zip(m.operators_m, m.operators_engaged, strict=True)  # (checked at decode: same length)
        ops = [(k, z) for k, (z, e) in enumerate(engaged, start=1) if e]
        c = self.latest_copilot
        W_m = self.arbitration.weights(
            ArbitrationInput(
                X_mf, X_cpf, x_ref, dt, X_d, ops or None, (m.sample_ns or m.send_ns) * 1e-9, c.send_ns * 1e-9
            )
        )
        W_m = clip(W_m, 0.0, 1.0)
        self.signals.record("copilot_received", now_ns, X_cpf)
        self._X_cpf = X_cpf
        offset = getattr(self.arbitration, "master_offset_m", None)
        if offset is not None:  # consensus: the master operators re-weighted inside X_mf
            self.signals.record("master_offset_m", now_ns, offset)
            self.signals.record("source_weights", now_ns, self.arbitration.source_weights[:, 0])
            X_mf = X_mf.copy()
            X_mf[:, 0] += offset
        return blend(W_m, X_cpf, X_mf), W_m  # Eq. 13

    def step(self, now_ns: int, publish: Publish) -> None:
        cfg = self.cfg
        dt = cfg.control_dt_s
        X_sc, W_m = self._final_command(now_ns)
        ee_now = np.asarray(self.robot_state.ee_pos_m)
        hold = X_sc is None
        x_wanted = None
        command_speed_m_s = 0.0
        if not hold:
            if self._held:  # resuming: no integral or derivative memory from before the hold
                self.pid.reset()
            v_cmd = self.pid.step(X_sc[:, 0], X_sc[:, 1], ee_now, dt)
            x_wanted = clip_to_box(ee_now + v_cmd * dt, self._box_lo_m, self._box_hi_m)
            command_speed_m_s = vector_norm(X_sc[:, 1])
        self._held = hold
        # Speed limit, hold (decelerate, keep position), rate-limited re-acquisition, contact-force limit.
        x_target = self.safety.safe_target(x_wanted, hold, dt, self.robot_state.force_n, command_speed_m_s)
        x_target = clip_to_box(x_target, self._box_lo_m, self._box_hi_m)
        if hold:
            X_sc = np.zeros((3, 3))
            X_sc[:, 0] = x_target  # while holding, the final command is where the robot is held
        q_sent = self.robot.command(x_target)
        self.robot_state = st = self.robot.step()
        publish(
            "state",
            SlaveState(
                station=cfg.station_id,
                epoch=self.epoch,
                seq=self.seq,
                send_ns=0,  # stamped by the transport at publish time
                ee_pos_m=np.asarray(st.ee_pos_m).tolist(),
                ee_vel_m_s=np.asarray(st.ee_vel_m_s).tolist(),
                force_n=np.asarray(st.force_n).tolist(),
                joint_pos_rad=np.asarray(st.joint_pos_rad).tolist(),
                estop_engaged=self.safety.estop.engaged,
                sample_ns=now_ns + int(round(dt * 1e9)),  # the state is read after this tick's physics
                final_m=X_sc[:, 0].tolist(),
                authority=self.safety.authority.value,
                engaged=self._engaged_pilots(now_ns),
                forward_delay_s=self._forward_delay_s,
            ),
        )
        self.seq += 1

        rec = self.signals.record
        rec("final", now_ns, X_sc)
        rec("weight", now_ns, W_m)
        rec("ee_target", now_ns, x_target)
        rec("joint_target", now_ns, q_sent)
        # The robot state read after this tick's physics belongs to the end of the tick.
        t_after = now_ns + int(round(dt * 1e9))
        rec("ee", t_after, st.ee_pos_m)
        rec("force_measured", t_after, st.force_n)
        rec("joints", t_after, st.joint_pos_rad)
        if self.viz is not None and self.viz.due(now_ns):
            v = self.viz
            v.set_time_ns(now_ns)
            if self.task is not None:
                x_ref = self.task.position_m((now_ns - self.t0_ns) * 1e-9)
                v.log_position("target", x_ref)
                v.log_path_point("target", x_ref)
            v.log_scalar("authority", AUTHORITY_CODES[self.safety.authority])
            if self.latest_master is not None:  # the measured age of each command in use
                v.log_scalar("delay/master_s", (now_ns - self.latest_master.send_ns) * 1e-9)
            if self.latest_copilot is not None:
                v.log_scalar("delay/copilot_s", (now_ns - self.latest_copilot.send_ns) * 1e-9)
            if self.latest_master is not None:
                v.log_position("delayed", state_array(self.latest_master)[:, 0])
            if self._X_mf is not None:
                v.log_position("restored", self._X_mf[:, 0])
            if self._X_cpf is not None:
                v.log_position("copilot", self._X_cpf[:, 0])
            v.log_position("final", X_sc[:, 0])
            v.log_vector("weights/copilot", W_m, ("x", "y", "z"))
            v.set_time_ns(t_after)
            v.log_joint_positions(st.joint_pos_rad)
            v.log_position("ee", st.ee_pos_m)
            v.log_path_point("ee", st.ee_pos_m)
            v.log_vector("force/measured", st.force_n, ("x", "y", "z"))
