"""What a live pilot's console shows, built from what the pilot's station consumed (pure).

A master's view takes the remote side only from the latest `SlaveState` its backward link released, so a
remote pilot sees the robot as late as it is; a co-pilot's view takes it from its LAN input. Times are
task seconds (since t0): a page's JSON numbers are doubles and cannot hold ns since 1970.
"""

from __future__ import annotations

import math

import numpy as np

from common.messages import EmergencyStop, SlaveState

ESTOP_REPEATS = 3
"""A pilot's stop or reset goes out on this many ticks in a row (a reset needs its sender's stream
confirmed: two in-sequence messages, `StreamGuard`)."""


def pilot_view(
    op,
    now_ns: int,
    t0_ns: int,
    slave: SlaveState | None,
    slave_received_ns: int | None,
    fused: np.ndarray | None,
    force_estimated_n: np.ndarray | None,
    force_measured_n: np.ndarray | None,
) -> dict:
    """The view of live pilot `op` at `now_ns`: its own command and enable, its station's fused command
    (X_mc or X_cpf), the force (estimated and measured, z) and the slave as received, with its ages."""
    remote = None
    if slave is not None and slave_received_ns is not None:
        remote = {
            "sample_t_s": (slave.sample_ns - t0_ns) * 1e-9,
            "received_t_s": (slave_received_ns - t0_ns) * 1e-9,
            "backward_delay_s": (slave_received_ns - slave.send_ns) * 1e-9,
            "forward_delay_s": slave.forward_delay_s,
            "ee_m": slave.ee_pos_m,
            "final_m": slave.final_m,
            "authority": slave.authority,
            "engaged": slave.engaged,
            "estop": bool(slave.estop_engaged),
        }
    if force_measured_n is None and slave is not None:
        force_measured_n = slave.force_n
    return {
        "type": "view",
        "t_s": (now_ns - t0_ns) * 1e-9,
        "t0_ms": t0_ns * 1e-6,
        "own_m": op.position_m(0.0).tolist(),
        "engaged": bool(op.engaged(0.0)),
        "fused_m": None if fused is None else fused[:, 0].tolist(),
        "force_estimated_n": None if force_estimated_n is None else float(force_estimated_n[2]),
        "force_measured_n": None if force_measured_n is None else float(force_measured_n[2]),
        "slave_age_ms": None if slave_received_ns is None else (now_ns - slave_received_ns) * 1e-6,
        "slave": remote,
    }


class EstopButton:
    """A live pilot's stop and reset, as its station sends them: each press goes out on ESTOP_REPEATS ticks
    in a row, in sequence, as a new epoch of the station's estop stream (the tick time of its first repeat).
    A new epoch per press confirms itself (a run of ESTOP_REPEATS) and is newer than any other sender of the
    same id before it (`teleop estop --as master` uses its own start time as epoch): a reset is never refused
    as `old_epoch` after one from the command line."""

    def __init__(self, station_id: str) -> None:
        self.station_id = station_id
        self.epoch: int | None = None
        self._pending: list[bool] = []
        self._seq = 0
        self._reason = ""

    def press(self, engaged: bool, reason: str) -> None:
        self._pending, self._reason = [engaged] * ESTOP_REPEATS, reason
        self.epoch, self._seq = None, 0  # the epoch is the tick of its first repeat

    def send_due(self, publish, now_ns: int) -> None:
        """Called at the start of each step: publish one pending repeat, if any."""
        if self._pending:
            engaged = self._pending.pop()
            if self.epoch is None:
                self.epoch = now_ns
            ids = {"station": self.station_id, "epoch": self.epoch, "seq": self._seq, "send_ns": 0}
            self._seq += 1
            publish("estop", EmergencyStop(**ids, engaged=engaged, reason=self._reason))


def hand_force(force_n, engaged: bool, max_force_n: float) -> tuple[float, float, float]:
    """The force a pilot's hand gets this tick: the station's rendered force, zero unless the pilot is
    engaged, scaled down (direction kept) to at most `max_force_n`."""
    if not engaged:
        return (0.0, 0.0, 0.0)
    f = [float(v) for v in force_n]
    n = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
    if not math.isfinite(n):
        return (0.0, 0.0, 0.0)
    k = 1.0 if n <= max_force_n else max_force_n / n
    return (k * f[0], k * f[1], k * f[2])
