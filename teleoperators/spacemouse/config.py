"""SpaceMouse mapping (pure): the cap's translation → deflection or displacement; buttons → deadman, clutch.

pyspacemouse reads the cap in ROS's convention (REP 103: x forward, away from you; y left; z up), each
axis in [−1, 1], which is the robot's world frame as the scenarios place the pilot (facing the robot from
behind its base). Rotations are not used (the tool's orientation is fixed).

- `rate` control (the default): the deflection, after a dead zone of `deadzone`, is a velocity: full
  deflection moves the command at `max_rate_m_s` on that axis (never faster than `max_ee_speed_m_s`).
- `position` control: the deflection times POSITION_RANGE_M is a displacement from where the stroke
  began, times `scale` (bumpless, as every position source); the cap springs back, so hold the clutch to
  let go without moving the command.

Hold the left button (button 0) to drive: the deadman. The right button (button 1) is the clutch (in
rate control it holds the command still). The SpaceMouse has no e-stop button of its own: use a
gamepad's, the keyboard's Esc, a console or `teleop estop`.
"""

from __future__ import annotations

from dataclasses import dataclass

from teleoperators.gamepad.config import dead_zone
from teleoperators.live import Sample

POSITION_RANGE_M = 0.05
"""Full deflection in position control, device metres (the cap moves about a centimetre; this is the
displacement it stands for before `scale`)."""


@dataclass(frozen=True)
class SpaceMouseConfig:
    control: str = "rate"
    deadzone: float = 0.08
    deadman_button: int = 0
    clutch_button: int = 1


def spacemouse_sample(
    seq: int, xyz: tuple[float, float, float], buttons: tuple[int, ...], cfg: SpaceMouseConfig
) -> Sample:
    """The `Sample` of one reading of the cap (x, y, z in [−1, 1], ROS convention) and its buttons."""
    d = tuple(dead_zone(float(v), cfg.deadzone) for v in xyz)
    if cfg.control == "position":
        d = tuple(POSITION_RANGE_M * v for v in d)

    def held(i: int) -> bool:
        return 0 <= i < len(buttons) and bool(buttons[i])

    return Sample(seq, d, held(cfg.deadman_button), held(cfg.clutch_button))
