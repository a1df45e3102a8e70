"""Co-pilot station configuration, built from a scenario."""

from __future__ import annotations

from dataclasses import dataclass

from common.scenario import Scenario


@dataclass(frozen=True)
class CopilotConfig:
    station_id: str = "copilot"
    control_dt_s: float = 0.01  # control period
    kalman_preset: str = "paper"  # "paper" | "consistent" (DESIGN.md §3)

    @classmethod
    def from_scenario(cls, s: Scenario, station_id: str = "copilot") -> CopilotConfig:
        return cls(station_id=station_id, control_dt_s=s.control_dt_s, kalman_preset=s.kalman.preset)
