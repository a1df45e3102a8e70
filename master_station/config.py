"""Master station configuration, built from a scenario (no link settings: control logic never sees them)."""

from __future__ import annotations

from dataclasses import dataclass

from common.scenario import Scenario


@dataclass(frozen=True)
class MasterConfig:
    station_id: str = "master"
    control_dt_s: float = 0.01  # control period
    kalman_preset: str = "paper"  # "paper" | "consistent" (DESIGN.md §3)
    n_masters: int = 2  # operators fused into X_mc
    force_source: str = "direct_reflection"  # the delayed measured force, until the estimator exists

    @classmethod
    def from_scenario(cls, s: Scenario, station_id: str = "master") -> MasterConfig:
        return cls(
            station_id=station_id,
            control_dt_s=s.control_dt_s,
            kalman_preset=s.kalman.preset,
            n_masters=len(s.masters),
        )
