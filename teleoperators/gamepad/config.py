"""Gamepad mapping (pure): sticks → a velocity deflection, buttons → deadman and e-stop; force → rumble.

The pad is read through SDL's GameController API, which gives every pad SDL knows (Xbox, PlayStation,
Switch Pro and the many in its mapping database) the same layout:

| robot axis (world) | stick | SDL controller axis | sign |
|---|---|---|---|
| x (away from the base) | left stick up | LEFTY (1) | − (SDL's y grows downward) |
| y (to the left) | left stick left | LEFTX (0) | − |
| z (up) | right stick up | RIGHTY (3) | − |

Each axis has a dead zone of `deadzone` (the rest is rescaled to [−1, 1]); full deflection commands
`max_rate_m_s` along that axis (`[[masters]] max_rate_m_s`), and the command never moves faster than
`[safety] max_ee_speed_m_s`. Hold the left shoulder button (LB / L1, SDL button 9) to drive: the deadman.
B / circle (SDL button 1) engages the emergency stop (reset it with `teleop estop --reset` or a console).
Rumble intensity is |F| / max_force_n (10 N unless the scenario says otherwise), on both motors.
`python -m teleoperators.gamepad.driver --list` shows the pads SDL sees.
"""

from __future__ import annotations

from dataclasses import dataclass

from teleoperators.live import Sample


@dataclass(frozen=True)
class GamepadConfig:
    axes: tuple[int, int, int] = (1, 0, 3)  # SDL controller axis for robot x, y, z
    signs: tuple[float, float, float] = (-1.0, -1.0, -1.0)
    deadzone: float = 0.12
    deadman_button: int = 9  # SDL_CONTROLLER_BUTTON_LEFTSHOULDER
    estop_button: int = 1  # SDL_CONTROLLER_BUTTON_B
    max_force_n: float = 10.0  # the force of full rumble


def dead_zone(v: float, dz: float) -> float:
    """0 inside ±dz, the rest rescaled so ±1 stays ±1."""
    a = abs(v)
    if a <= dz:
        return 0.0
    return (1.0 if v > 0 else -1.0) * min(1.0, (a - dz) / (1.0 - dz))


def _get(seq: tuple, i: int, default):
    return seq[i] if 0 <= i < len(seq) else default


def gamepad_sample(
    seq: int, axes: tuple[float, ...], buttons: tuple[bool, ...], cfg: GamepadConfig
) -> Sample:
    """The `Sample` (rate deflection in [−1, 1]³, deadman) of one reading of the pad."""
    d = tuple(
        s * dead_zone(float(_get(axes, a, 0.0)), cfg.deadzone)
        for a, s in zip(cfg.axes, cfg.signs, strict=True)
    )
    return Sample(seq, d, bool(_get(buttons, cfg.deadman_button, False)))


def estop_pressed(buttons: tuple[bool, ...], cfg: GamepadConfig) -> bool:
    return bool(_get(buttons, cfg.estop_button, False))


def rumble_intensity(force_n, max_force_n: float) -> float:
    """Rumble in [0, 1]: the force's magnitude over the force of full rumble."""
    n = sum(float(v) ** 2 for v in force_n) ** 0.5
    return max(0.0, min(1.0, n / max_force_n)) if max_force_n > 0 else 0.0
