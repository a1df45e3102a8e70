"""Names and colours of what a run shows, as the paper names it: one table for the Rerun viewer and the
figures (teleop/plots.py), so a command has the same symbol and colour in both.

Pure data, no I/O: `command_style(name)` for a command or position (`world/<name>`,
`plots/position/<axis>/<name>`), `SCALAR_STYLES` for the other series by entity path.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Style:
    label: str  # the paper's symbol (or a short name where the paper has none)
    color: str  # "#rrggbb"
    meaning: str

    @property
    def rgb(self) -> tuple[int, int, int]:
        return int(self.color[1:3], 16), int(self.color[3:5], 16), int(self.color[5:7], 16)


COMMANDS: dict[str, Style] = {
    "target": Style("X_ref", "#000000", "the task's reference path"),
    "master_fused": Style("X_mc", "#1f77b4", "the masters' Kalman-fused command (Eq. 3-6)"),
    "delayed": Style("X_d", "#7f7f7f", "X_mc as the slave received it, one forward delay old"),
    "restored": Style("X_mf", "#d4a017", "X_d restored for the delay (DDPG1 or history)"),
    "copilot": Style("X_cpf", "#ff7f0e", "the co-pilot's filtered command, as the slave received it"),
    "copilot_filtered": Style("X_cpf at co-pilot", "#fdae6b", "X_cpf at the co-pilot, before the LAN link"),
    "final": Style("X_sc", "#2ca02c", "the blended final command sent to the robot (Eq. 13)"),
    "ee": Style("X_s", "#d62728", "the tool tip, measured"),
}
# Each operator, in order: masters X_m1, X_m2, … and the co-pilot's own operators.
_OPERATOR_COLORS = ("#9467bd", "#e377c2", "#8c564b", "#bcbd22", "#aec7e8", "#c5b0d5", "#f7b6d2", "#c49c94")


def command_style(name: str) -> Style:
    """The style of a position series by its name (`master_2`, `final`, …)."""
    if name in COMMANDS:
        return COMMANDS[name]
    role, _, k = name.rpartition("_")
    if role in ("master", "copilot") and k.isdigit():
        label = f"X_m{k}" if role == "master" else f"X_cp{k}"
        color = _OPERATOR_COLORS[(int(k) - 1 + (4 if role == "copilot" else 0)) % len(_OPERATOR_COLORS)]
        return Style(label, color, f"{role} operator {k}'s command")
    return Style(name, "#444444", name)


_AXIS_COLORS = {"x": "#d62728", "y": "#2ca02c", "z": "#1f77b4"}
SCALAR_STYLES: dict[str, Style] = {
    **{
        f"weights/copilot/{a}": Style(f"W_m ({a})", color, f"co-pilot weight, {a} axis")
        for a, color in _AXIS_COLORS.items()
    },
    **{
        f"force/{kind}/{a}": Style(label, color, f"{meaning}, {a} axis")
        for a in _AXIS_COLORS
        for kind, label, color, meaning in (
            ("measured", "F_s measured", "#d62728", "contact force measured at the slave"),
            ("received", "F_s received", "#7f7f7f", "measured force as the master received it, delayed"),
            ("rendered", "F_m rendered", "#1f77b4", "force rendered at the master (estimated or reflected)"),
        )
    },
    "delay/master_s": Style("T_m measured", "#1f77b4", "age of the master command the slave used"),
    "delay/copilot_s": Style("co-pilot age", "#ff7f0e", "age of the co-pilot command the slave used"),
    "authority": Style("authority", "#000000", "0 blend, 1 master only, 2 co-pilot only, 3 hold, 4 e-stop"),
}
