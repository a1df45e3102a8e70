"""The live-source framework: device samples, the pure position mapping, and the operator that holds it.

Position control with workspace scaling and a clutch (indexing), as on a haptic master or dVRK:

    while engaged and not clutched:  goal = anchor_robot + scale · (device − anchor_device)
    on engaging or un-clutching:     anchor_device = device, anchor_robot = the command now   (bumpless)
    every tick:                      command += clip_norm(goal − command, max_speed · dt)
                                     command = clip(command, workspace_min, workspace_max)

Rate control, for devices that spring back to centre (a gamepad's sticks, keys, a SpaceMouse's cap):
the sample's `device_m` is a deflection in [−1, 1] per axis, and

    while engaged and not clutched:  command += clip_norm(max_rate · deflection, max_speed) · dt

which is bumpless by construction (a centred device commands no motion).

A sample older than `heartbeat_timeout_s` (measured at the tick as its age), or none, counts as released:
the pilot leaves the fusion at that tick and the command holds where it is. `map_position` is a pure
function of (state, sample, age, settings), so a recorded run replays bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

HEARTBEAT_TIMEOUT_S = 0.1
"""A live sample older than this at a tick means the pilot let go (deadman released)."""

SAMPLE_FIELDS = ("seq", "age_s", "x_m", "y_m", "z_m", "enable", "clutch")
"""What a tick consumed, as recorded per tick (`live_<k>` signal): `seq` and `age_s` −1 when there was no
sample (JSON has no infinity)."""


@dataclass(frozen=True)
class Sample:
    """One reading of a live device, in the device's own frame (metres)."""

    seq: int
    """Increases with every reading of one source (the console's message counter)."""
    device_m: tuple[float, float, float]
    enable: bool
    """Hold-to-enable (deadman) held."""
    clutch: bool = False
    """Clutch open (indexing): the device moves without moving the command."""


@dataclass(frozen=True)
class MappingConfig:
    """How device motion becomes a command inside the scenario's safety workspace."""

    scale: float
    """Robot metres per device metre."""
    workspace_min_m: tuple[float, float, float]
    workspace_max_m: tuple[float, float, float]
    max_speed_m_s: float
    """The command moves at most this fast ([safety] max_ee_speed_m_s): engaging never jumps."""
    control_dt_s: float
    heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S
    control: str = "position"
    """"position" or "rate" (module docstring)."""
    max_rate_m_s: float = 0.1
    """Rate control: the speed of a full deflection on one axis."""


@dataclass(frozen=True)
class MappingState:
    command_m: tuple[float, float, float]
    """The pilot's command (always inside the workspace)."""
    engaged: bool = False
    anchor_device_m: tuple[float, float, float] | None = None
    """Device position when the current stroke began (None while released or clutched)."""
    anchor_robot_m: tuple[float, float, float] | None = None


def initial_state(start_m, cfg: MappingConfig) -> MappingState:
    """Released, commanding `start_m` clipped into the workspace."""
    lo, hi = cfg.workspace_min_m, cfg.workspace_max_m
    return MappingState(
        command_m=tuple(min(max(float(v), a), b) for v, a, b in zip(start_m, lo, hi, strict=True))
    )


def map_position(
    state: MappingState, sample: Sample | None, age_s: float, cfg: MappingConfig
) -> MappingState:
    """One tick of position control (module docstring). `age_s`: the sample's age at this tick."""
    fresh = sample is not None and age_s <= cfg.heartbeat_timeout_s
    engaged = fresh and sample.enable
    if not engaged:
        return replace(state, engaged=False, anchor_device_m=None, anchor_robot_m=None)
    if sample.clutch:  # indexing: still engaged (in the fusion), the command holds
        return replace(state, engaged=True, anchor_device_m=None, anchor_robot_m=None)
    anchor_dev, anchor_rob = state.anchor_device_m, state.anchor_robot_m
    step_max = cfg.max_speed_m_s * cfg.control_dt_s
    if cfg.control == "rate":
        rate = cfg.max_rate_m_s * cfg.control_dt_s
        delta = [rate * max(-1.0, min(1.0, d)) for d in sample.device_m]
    else:
        if anchor_dev is None:  # a new stroke starts where the command is: bumpless
            anchor_dev, anchor_rob = sample.device_m, state.command_m
        goal = [
            r + cfg.scale * (d - a) for r, d, a in zip(anchor_rob, sample.device_m, anchor_dev, strict=True)
        ]
        delta = [g - c for g, c in zip(goal, state.command_m, strict=True)]
    norm = math.sqrt(sum(d * d for d in delta))
    if norm > step_max:
        delta = [d * (step_max / norm) for d in delta]
    lo, hi = cfg.workspace_min_m, cfg.workspace_max_m
    command = tuple(min(max(c + d, a), b) for c, d, a, b in zip(state.command_m, delta, lo, hi, strict=True))
    return MappingState(command, True, anchor_dev, anchor_rob)


def sample_row(sample: Sample | None, age_s: float) -> list[float]:
    """The recorded form of what a tick consumed (`SAMPLE_FIELDS`); exact in float64."""
    if sample is None:
        return [-1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    return [float(sample.seq), age_s, *sample.device_m, float(sample.enable), float(sample.clutch)]


def row_sample(row) -> tuple[Sample | None, float]:
    """`sample_row` read back."""
    seq, age_s, x, y, z, enable, clutch = (float(v) for v in row)
    if seq < 0:
        return None, math.inf
    return Sample(int(seq), (x, y, z), enable > 0.5, clutch > 0.5), age_s


class LiveOperator:
    """An `Operator` and its `Deadman` in one: the shell hands it each tick's sample (`hand_over`) before
    the station steps; `position_m` and `engaged` then answer for that tick. No clock, no I/O."""

    def __init__(self, name: str, cfg: MappingConfig, start_m, source: str = "console") -> None:
        self.name = name
        self.cfg = cfg
        self.source = source  # the scenario's `source`: which shell feeds it (console, a device)
        self.state = initial_state(start_m, cfg)
        self._command = np.array(self.state.command_m)
        self.last_row: list[float] = sample_row(None, -1.0)

    def hand_over(self, sample: Sample | None, age_s: float) -> None:
        self.state = map_position(self.state, sample, age_s, self.cfg)
        self._command = np.array(self.state.command_m)
        self.last_row = sample_row(sample, age_s)

    def position_m(self, t_s: float) -> np.ndarray:
        return self._command

    def engaged(self, t_s: float) -> bool:
        return self.state.engaged
