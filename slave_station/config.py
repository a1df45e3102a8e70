"""Slave station configuration, built from a scenario (no link settings: control logic never sees them)."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.control import (
    Arbitration,
    FixedArbitration,
    LinearExtrapolation,
    NoRestoration,
    PidGains,
    Restoration,
)
from common.scenario import SURFACE_TOP_Z_M, Scenario


@dataclass(frozen=True)
class SlaveConfig:
    station_id: str = "slave"
    control_dt_s: float = 0.01  # control period
    restoration: str = "linear_extrapolation"  # "none" | "linear_extrapolation" (DDPG modes: learning issue)
    arbitration: str = "fixed"  # "fixed" | "master_only" | "copilot_only"
    fixed_copilot_weight: float = 0.5
    copilot_enabled: bool = True
    workspace_min_m: tuple[float, float, float] = (
        0.25,
        -0.40,
        0.18,
    )  # workspace box the target is clipped to
    workspace_max_m: tuple[float, float, float] = (0.85, 0.40, 0.70)
    max_ee_speed_m_s: float = 0.25  # ISO 10218-1 reduced speed
    pid: PidGains = field(default_factory=PidGains)
    surface: str = "soft_silicon"  # material under the tool
    surface_top_z_m: float = SURFACE_TOP_Z_M
    physics_substeps: int = 4  # PyBullet steps per control tick
    gui: bool = False  # PyBullet GUI instead of DIRECT

    @classmethod
    def from_scenario(cls, s: Scenario, station_id: str = "slave", gui: bool = False) -> SlaveConfig:
        return cls(
            station_id=station_id,
            control_dt_s=s.control_dt_s,
            restoration=s.restoration.mode,
            arbitration=s.arbitration.mode,
            fixed_copilot_weight=s.arbitration.fixed_copilot_weight,
            copilot_enabled=s.copilot.enabled,
            workspace_min_m=tuple(s.safety.workspace_min_m),
            workspace_max_m=tuple(s.safety.workspace_max_m),
            max_ee_speed_m_s=s.safety.max_ee_speed_m_s,
            surface=s.task.surface,
            gui=gui,
        )


def make_restoration(cfg: SlaveConfig) -> Restoration:
    if cfg.restoration == "none":
        return NoRestoration()
    if cfg.restoration == "linear_extrapolation":
        return LinearExtrapolation()
    raise ValueError(
        f"restoration mode {cfg.restoration!r} is not available in this build; "
        "use 'none' or 'linear_extrapolation'"
    )


def make_arbitration(cfg: SlaveConfig) -> Arbitration:
    if cfg.arbitration == "fixed":
        return FixedArbitration(cfg.fixed_copilot_weight)
    if cfg.arbitration == "master_only":
        return FixedArbitration(0.0, name="master_only")
    if cfg.arbitration == "copilot_only":
        return FixedArbitration(1.0, name="copilot_only")
    raise ValueError(
        f"arbitration mode {cfg.arbitration!r} is not available in this build; "
        "use 'fixed', 'master_only' or 'copilot_only'"
    )
