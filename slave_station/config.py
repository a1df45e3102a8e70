"""Slave station configuration, built from a scenario (no link settings: control logic never sees them)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from common.consensus import ConsensusArbitration
from common.control import (
    Arbitration,
    FixedArbitration,
    HistoryRestoration,
    LearnedArbitration,
    LearnedRestoration,
    LinearExtrapolation,
    NoRestoration,
    PidGains,
    Restoration,
    UnknownTargetArbitration,
)
from common.ddpg import load_actor
from common.history import HistoryPredictor
from common.provenance import MODELS_DIR, repo_path
from common.safety import SafetyLimits
from common.scenario import SURFACE_TOP_Z_M, Scenario
from common.scored_blend import ScoredBlendRestoration

SHIPPED_MODELS = {
    "ddpg": "restoration_ddpg.npz",
    "ddpg_age": "restoration_ddpg_age.npz",
    "history_lstsq": "restoration_history_lstsq.npz",
    "arbitration": "arbitration_ddpg.npz",
}


@dataclass(frozen=True)
class SlaveConfig:
    station_id: str = "slave"
    control_dt_s: float = 0.01  # control period
    restoration: str = "scored_blend"  # see common.scenario.RestorationConfig for the modes
    arbitration: str = "ddpg"  # see common.scenario.ArbitrationConfig for the modes
    fixed_copilot_weight: float = 0.5
    weight_bounds: tuple[float, float] = (0.0, 1.0)  # Remark 3
    initial_copilot_weight: float = 0.5
    max_weight_rate_per_s: float = 5.0  # at 2/s the limiter, not DDPG2, bounded the blend (docs/results.md)
    restoration_model: str | None = None  # None: the shipped model for the mode
    arbitration_model: str | None = None
    copilot_enabled: bool = True
    workspace_min_m: tuple[float, float, float] = (
        0.25,
        -0.40,
        0.18,
    )  # workspace box the target is clipped to
    workspace_max_m: tuple[float, float, float] = (0.85, 0.40, 0.70)
    max_ee_speed_m_s: float = 0.25  # ISO 10218-1 reduced speed
    pid: PidGains = field(default_factory=PidGains)
    safety: SafetyLimits = field(default_factory=SafetyLimits)  # freshness, fail-over, hold, force limit
    surface: str = "soft_silicon"  # material under the tool
    surface_top_z_m: float = SURFACE_TOP_Z_M
    max_physics_dt_s: float = 0.0025  # longest PyBullet step: 4 substeps a tick at 100 Hz, 1 at 1 kHz
    ik_rate_hz: float = 100.0  # full IK solves per second; ticks between them use a Jacobian correction
    gui: bool = False  # PyBullet GUI instead of DIRECT

    @property
    def physics_substeps(self) -> int:
        """PyBullet steps per control tick: enough that none is longer than max_physics_dt_s."""
        return max(1, math.ceil(self.control_dt_s / self.max_physics_dt_s - 1e-9))

    @property
    def ik_every_ticks(self) -> int:
        """Control ticks per full IK solve (1 at 100 Hz: every tick; 10 at 1 kHz)."""
        return max(1, round(1.0 / (self.control_dt_s * self.ik_rate_hz)))

    @classmethod
    def from_scenario(cls, s: Scenario, station_id: str = "slave", gui: bool = False) -> SlaveConfig:
        return cls(
            station_id=station_id,
            control_dt_s=s.control_dt_s,
            restoration=s.restoration.mode,
            arbitration=s.arbitration_mode,
            fixed_copilot_weight=s.arbitration.fixed_copilot_weight,
            weight_bounds=tuple(s.arbitration.weight_bounds),
            initial_copilot_weight=s.arbitration.initial_copilot_weight,
            max_weight_rate_per_s=s.arbitration.max_weight_rate_per_s,
            restoration_model=s.restoration.model,
            arbitration_model=s.arbitration.model,
            copilot_enabled=s.copilot.enabled,
            workspace_min_m=tuple(s.safety.workspace_min_m),
            workspace_max_m=tuple(s.safety.workspace_max_m),
            max_ee_speed_m_s=s.safety.max_ee_speed_m_s,
            safety=SafetyLimits(
                stale_after_s=s.safety.stale_after_s,
                watchdog_timeout_ms=s.safety.watchdog_timeout_ms,
                copilot_takeover=s.safety.copilot_takeover,
                max_ee_speed_m_s=s.safety.max_ee_speed_m_s,
                hold_decel_m_s2=s.safety.hold_decel_m_s2,
                max_ee_accel_m_s2=s.safety.max_ee_accel_m_s2,
                reacquire_speed_m_s=s.safety.reacquire_speed_m_s,
                max_force_n=s.safety.max_force_n,
            ),
            surface=s.task.surface,
            gui=gui,
        )


def model_path(explicit: str | None, kind: str) -> Path:
    """The model file for `kind`: the scenario's (relative to the repo root) or the shipped one."""
    if explicit:
        return repo_path(explicit)
    return MODELS_DIR / SHIPPED_MODELS[kind]


def make_restoration(cfg: SlaveConfig) -> Restoration:
    """The restoration strategy; learned modes load their model (ModelError naming the file)."""
    if cfg.restoration == "none":
        return NoRestoration()
    if cfg.restoration == "linear_extrapolation":
        return LinearExtrapolation()
    if cfg.restoration in ("ddpg", "ddpg_age"):
        path = model_path(cfg.restoration_model, cfg.restoration)
        return LearnedRestoration(load_actor(path, kind=cfg.restoration), cfg.restoration, str(path))
    if cfg.restoration == "history_lstsq":
        path = model_path(cfg.restoration_model, cfg.restoration)
        return HistoryRestoration(HistoryPredictor.load(path), str(path))
    if cfg.restoration == "scored_blend":  # its history predictor is history_lstsq's model
        path = model_path(cfg.restoration_model, "history_lstsq")
        return ScoredBlendRestoration(
            HistoryPredictor.load(path), cfg.max_ee_speed_m_s, cfg.control_dt_s, str(path)
        )
    raise ValueError(
        f"restoration mode {cfg.restoration!r} is not available; "
        "use 'none', 'linear_extrapolation', 'ddpg', 'ddpg_age', 'history_lstsq' or 'scored_blend'"
    )


def make_arbitration(cfg: SlaveConfig) -> Arbitration:
    if cfg.arbitration == "fixed":
        return FixedArbitration(cfg.fixed_copilot_weight)
    if cfg.arbitration == "master_only":
        return FixedArbitration(0.0, name="master_only")
    if cfg.arbitration == "copilot_only":
        return FixedArbitration(1.0, name="copilot_only")
    if cfg.arbitration == "ddpg":
        path = model_path(cfg.arbitration_model, "arbitration")
        return LearnedArbitration(
            load_actor(path, kind="arbitration"),
            cfg.weight_bounds,
            cfg.initial_copilot_weight,
            cfg.max_weight_rate_per_s,
            str(path),
        )
    if cfg.arbitration == "unknown_target":
        return UnknownTargetArbitration(
            cfg.weight_bounds, cfg.initial_copilot_weight, cfg.max_weight_rate_per_s
        )
    if cfg.arbitration == "consensus":
        return ConsensusArbitration(cfg.weight_bounds, cfg.initial_copilot_weight, cfg.max_weight_rate_per_s)
    raise ValueError(
        f"arbitration mode {cfg.arbitration!r} is not available; "
        "use 'fixed', 'master_only', 'copilot_only', 'ddpg', 'unknown_target' or 'consensus'"
    )
