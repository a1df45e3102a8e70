"""Master station configuration, built from a scenario (no link settings: control logic never sees them)."""

from __future__ import annotations

from dataclasses import dataclass

from common.provenance import MODELS_DIR
from common.scenario import Scenario

DEFAULT_FORCE_MODEL = str(MODELS_DIR / "force_estimator.npz")
"""The fitted IT2 force estimator shipped in the repo (`teleop train force` rebuilds it)."""


@dataclass(frozen=True)
class MasterConfig:
    station_id: str = "master"
    control_dt_s: float = 0.01  # control period
    kalman_preset: str = "paper"  # "paper" | "consistent" (DESIGN.md §3)
    n_masters: int = 2  # operators fused into X_mc
    force_source: str = (
        "estimator"  # "estimator" (sensorless, delay-free) | "direct_reflection" (delayed F_se)
    )
    force_model_path: str = DEFAULT_FORCE_MODEL  # the fitted estimator (.npz)
    surface: str = "soft_silicon"  # the material under the pen: the estimator's context, from [task] surface
    force_stream_timeout_ms: float = 300.0  # no slave state for this long → render zero force

    @classmethod
    def from_scenario(cls, s: Scenario, station_id: str = "master") -> MasterConfig:
        return cls(
            station_id=station_id,
            control_dt_s=s.control_dt_s,
            kalman_preset=s.kalman.preset,
            n_masters=len(s.masters),
            surface=s.task.surface,
        )
