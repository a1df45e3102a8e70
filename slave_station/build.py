"""Assemble the slave station with its simulated iiwa (used by `__main__` and the offline runner)."""

from __future__ import annotations

from common.assembly import task_path
from common.scenario import Scenario
from slave_station.config import SlaveConfig, make_arbitration, make_restoration
from slave_station.robot import IiwaSim, RobotConfig
from slave_station.station import SlaveStation


def build_slave(s: Scenario, *, epoch: int, signals, viz, gui: bool = False) -> SlaveStation:
    """The slave station with its simulated iiwa (shared with the offline runner)."""
    cfg = SlaveConfig.from_scenario(s, gui=gui)
    robot = IiwaSim(
        RobotConfig(
            control_dt_s=cfg.control_dt_s,
            substeps=cfg.physics_substeps,
            ik_every_ticks=cfg.ik_every_ticks,
            gui=cfg.gui,
            surface=cfg.surface,
            surface_top_z_m=cfg.surface_top_z_m,
        )
    )
    return SlaveStation(
        cfg,
        robot,
        make_restoration(cfg),
        make_arbitration(cfg),
        task=task_path(s) if s.task.has_target else None,  # a free task has no target to arbitrate on
        t0_ns=0,
        epoch=epoch,
        signals=signals,
        viz=viz,
    )
