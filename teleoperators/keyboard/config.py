"""Keyboard mapping (pure): the set of held keys → a velocity deflection, the deadman and the e-stop.

| keys | robot axis (world) |
|---|---|
| W / S, or ↑ / ↓ | +x / −x (away from / toward the base) |
| A / D, or ← / → | +y / −y (left / right) |
| R / F, or Page Up / Page Down | +z / −z (up / down) |

A held key is a full deflection on its axis (opposite keys cancel): the command moves at
`max_rate_m_s` per axis, never faster than `[safety] max_ee_speed_m_s`. Hold the space bar to drive (the
deadman: let go and the pilot leaves the fusion at once). Esc engages the emergency stop (reset it with
`teleop estop --reset` or a console). Keys are named as pynput names them: a character ("w") or a
special key ("space", "up", "esc", "page_up").
"""

from __future__ import annotations

from dataclasses import dataclass, field

from teleoperators.live import Sample

DEFAULT_KEYS = {
    "+x": ("w", "up"),
    "-x": ("s", "down"),
    "+y": ("a", "left"),
    "-y": ("d", "right"),
    "+z": ("r", "page_up"),
    "-z": ("f", "page_down"),
}


@dataclass(frozen=True)
class KeyboardConfig:
    keys: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(DEFAULT_KEYS))
    deadman_key: str = "space"
    estop_key: str = "esc"


def keyboard_sample(seq: int, held: frozenset[str], cfg: KeyboardConfig) -> Sample:
    """The `Sample` (rate deflection, deadman) of the keys held now."""

    def axis(name: str) -> float:
        plus = any(k in held for k in cfg.keys["+" + name])
        minus = any(k in held for k in cfg.keys["-" + name])
        return float(plus) - float(minus)

    return Sample(seq, (axis("x"), axis("y"), axis("z")), cfg.deadman_key in held)


def estop_pressed(held: frozenset[str], cfg: KeyboardConfig) -> bool:
    return cfg.estop_key in held
